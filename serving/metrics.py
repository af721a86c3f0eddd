"""``GET /metrics``: the server's counters in the Prometheus text format (version 0.0.4).

Hand-written (no client library): counters and histograms with fixed buckets, per
worker process (with ``--workers N`` each process answers with its own numbers, as
``/healthz`` does). Families:

* ``flair_rec_http_requests_total{route, status}`` counter;
* ``flair_rec_http_request_duration_seconds{route}`` histogram (whole request, body
  parsing and serialisation included);
* ``flair_rec_recommend_stage_seconds{stage}`` histogram per stage of a recommend call:
  ``actor`` (ONNX actor), ``search`` (faiss), ``candidates`` (de-duplication, exclusions),
  ``selection`` (ONNX selection), ``slate`` (top-m or the ε-mixing draw);
* ``flair_rec_recommended_slates_total`` counter;
* ``flair_rec_log_rows_total{log, outcome}`` counter of decision / feedback log rows
  (``logged``: in a visible part; ``dropped``: could not be written) and
  ``flair_rec_log_rows_pending{log}`` gauge;
* ``flair_rec_model_info{model_version, index_version, agent}`` gauge, always 1: the
  version served now (after a reload, only the new one);
* ``flair_rec_bundle_reloads_total{outcome}`` counter of reloads (``ok``, ``failed``).
"""

from __future__ import annotations

import math
import threading
from collections import defaultdict

LATENCY_BUCKETS = (0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0,
                   2.5, 5.0, 10.0)
STAGE_BUCKETS = (0.00005, 0.0001, 0.00025, 0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05,
                 0.1, 0.25, 1.0)
ROUTES = ("/v1/recommend", "/v1/feedback", "/healthz", "/readyz", "/metrics", "/v1/metadata",
          "/v1/admin/reload")
CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"


class Histogram:
    """Cumulative buckets, sum and count of observations (one label set)."""

    def __init__(self, buckets: tuple[float, ...]) -> None:
        self.buckets = buckets
        self.counts = [0] * len(buckets)
        self.sum = 0.0
        self.count = 0

    def observe(self, value: float) -> None:
        self.sum += value
        self.count += 1
        for i, bound in enumerate(self.buckets):
            if value <= bound:
                self.counts[i] += 1
                break

    def lines(self, name: str, labels: str) -> list[str]:
        sep = "," if labels else ""
        out, running = [], 0
        for bound, count in zip(self.buckets, self.counts, strict=True):
            running += count
            out.append(f'{name}_bucket{{{labels}{sep}le="{_number(bound)}"}} {running}')
        out.append(f'{name}_bucket{{{labels}{sep}le="+Inf"}} {self.count}')
        braces = f"{{{labels}}}" if labels else ""
        out.append(f"{name}_sum{braces} {_number(self.sum)}")
        out.append(f"{name}_count{braces} {self.count}")
        return out


class ServerMetrics:
    """What one worker process counts; :meth:`render` is the ``/metrics`` body."""

    def __init__(self, *, model_version: str, index_version: str, agent: str) -> None:
        self.info = {"model_version": model_version, "index_version": index_version,
                     "agent": agent}
        self.lock = threading.Lock()
        self.requests: dict[tuple[str, int], int] = defaultdict(int)
        self.latency: dict[str, Histogram] = {}
        self.stages: dict[str, Histogram] = {}
        self.slates = 0
        self.reloads = {"ok": 0, "failed": 0}

    def set_model(self, *, model_version: str, index_version: str, agent: str) -> None:
        """The bundle version served from now on (after a reload)."""
        self.info = {"model_version": model_version, "index_version": index_version,
                     "agent": agent}

    def observe_reload(self, *, ok: bool) -> None:
        with self.lock:
            self.reloads["ok" if ok else "failed"] += 1

    def route(self, path: str) -> str:
        """A known route or ``other`` (unknown paths must not grow the label set)."""
        return path if path in ROUTES else "other"

    def observe_request(self, path: str, status: int, seconds: float) -> None:
        route = self.route(path)
        with self.lock:
            self.requests[(route, int(status))] += 1
            self.latency.setdefault(route, Histogram(LATENCY_BUCKETS)).observe(seconds)

    def observe_recommend(self, slates: int, stages: dict[str, float]) -> None:
        with self.lock:
            self.slates += slates
            for stage, seconds in stages.items():
                self.stages.setdefault(stage, Histogram(STAGE_BUCKETS)).observe(seconds)

    def render(self, logs: dict[str, dict | None]) -> str:
        """The text exposition; ``logs``: ``{"decision": stats, "feedback": stats}``."""
        lines = ["# HELP flair_rec_model_info The bundle this worker serves.",
                 "# TYPE flair_rec_model_info gauge",
                 f"flair_rec_model_info{{{_labels(self.info)}}} 1",
                 "# HELP flair_rec_bundle_reloads_total Bundle reloads, by outcome.",
                 "# TYPE flair_rec_bundle_reloads_total counter",
                 *(f'flair_rec_bundle_reloads_total{{outcome="{outcome}"}} {count}'
                   for outcome, count in self.reloads.items()),
                 "# HELP flair_rec_http_requests_total HTTP requests answered, by route and "
                 "status.", "# TYPE flair_rec_http_requests_total counter"]
        with self.lock:
            for (route, status), count in sorted(self.requests.items()):
                lines.append(f"flair_rec_http_requests_total{{"
                             f"{_labels({'route': route, 'status': str(status)})}}} {count}")
            lines += ["# HELP flair_rec_http_request_duration_seconds Time to answer a "
                      "request, by route.",
                      "# TYPE flair_rec_http_request_duration_seconds histogram"]
            for route, histogram in sorted(self.latency.items()):
                lines += histogram.lines("flair_rec_http_request_duration_seconds",
                                         _labels({"route": route}))
            lines += ["# HELP flair_rec_recommend_stage_seconds Time of each stage of a "
                      "recommend call.", "# TYPE flair_rec_recommend_stage_seconds histogram"]
            for stage, histogram in sorted(self.stages.items()):
                lines += histogram.lines("flair_rec_recommend_stage_seconds",
                                         _labels({"stage": stage}))
            lines += ["# HELP flair_rec_recommended_slates_total Slates recommended.",
                      "# TYPE flair_rec_recommended_slates_total counter",
                      f"flair_rec_recommended_slates_total {self.slates}"]
        lines += ["# HELP flair_rec_log_rows_total Log rows written (logged) or lost "
                  "(dropped), by log.", "# TYPE flair_rec_log_rows_total counter"]
        pending = []
        for log, stats in logs.items():
            if stats is None:
                continue
            for outcome in ("logged", "dropped"):
                lines.append(f"flair_rec_log_rows_total{{"
                             f"{_labels({'log': log, 'outcome': outcome})}}} "
                             f"{stats[f'rows_{outcome}']}")
            pending.append(f"flair_rec_log_rows_pending{{{_labels({'log': log})}}} "
                           f"{stats['rows_pending']}")
        lines += ["# HELP flair_rec_log_rows_pending Log rows buffered, not yet in a visible "
                  "part.", "# TYPE flair_rec_log_rows_pending gauge", *pending]
        return "\n".join(lines) + "\n"


def _labels(labels: dict[str, str]) -> str:
    return ",".join(f'{key}="{_escape(str(value))}"' for key, value in labels.items())


def _escape(value: str) -> str:
    return value.replace("\\", "\\\\").replace("\n", "\\n").replace('"', '\\"')


def _number(value: float) -> str:
    if math.isinf(value):
        return "+Inf" if value > 0 else "-Inf"
    return repr(float(value)) if not float(value).is_integer() else f"{value:.1f}"
