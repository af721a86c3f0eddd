"""``GET /metrics``: the server's counters in the Prometheus text format, by prometheus_client.

Totals across workers: ``flair-rec serve`` points ``PROMETHEUS_MULTIPROC_DIR`` at a fresh
folder before any worker starts, every worker writes its samples there (prometheus_client's
multiprocess mode), and whichever worker answers a scrape reads them all: one scrape gives
the server's totals, ``--workers N`` or not. An app made in a process without that
variable (``create_app`` in a test or a notebook) counts in its own registry. Families:

* ``flair_rec_http_requests_total{route, status}`` counter;
* ``flair_rec_http_request_duration_seconds{route}`` histogram (whole request, body
  parsing and serialisation included);
* ``flair_rec_recommend_stage_seconds{stage}`` histogram per stage of a recommend call
  (one call answers a micro-batch of requests): ``actor`` (ONNX actor), ``search``
  (faiss), ``candidates`` (de-duplication, exclusions), ``selection`` (ONNX selection),
  ``slate`` (top-m or the ε-mixing draw, and the answers' ids);
* ``flair_rec_recommend_batch_requests`` histogram: requests answered by one call;
* ``flair_rec_recommended_slates_total`` counter;
* ``flair_rec_exclude_unknown_ids_total`` counter: ``exclude`` ids the served catalog
  does not hold (ignored; e.g. items retired by ``bundle update``);
* ``flair_rec_log_rows_total{log, outcome}`` counter of decision / feedback log rows
  (``logged``: in a visible part; ``dropped``: could not be written) and
  ``flair_rec_log_rows_pending{log}`` gauge (summed over live workers);
* ``flair_rec_model_info{model_version, index_version, agent}`` gauge: 1 for a version a
  live worker serves now, 0 for one it served before a reload;
* ``flair_rec_bundle_reloads_total{outcome}`` counter of reloads (``ok``, ``failed``);
* ``process_cpu_seconds_total``, ``process_resident_memory_bytes``, ``process_open_fds``,
  ``process_start_time_seconds``, each ``{pid}``: every live server process (the
  supervisor and its workers), and ``flair_rec_workers``, how many of them serve.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

MULTIPROC_ENV = "PROMETHEUS_MULTIPROC_DIR"
SUPERVISOR_ENV = "FLAIR_REC_SERVE_SUPERVISOR"
LATENCY_BUCKETS = (0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0,
                   2.5, 5.0, 10.0)
STAGE_BUCKETS = (0.00005, 0.0001, 0.00025, 0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05,
                 0.1, 0.25, 1.0)
BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128)
ROUTES = ("/v1/recommend", "/v1/feedback", "/healthz", "/readyz", "/metrics", "/v1/metadata",
          "/v1/admin/reload")
_PID_FILE = re.compile(r"_(\d+)\.db$")


def multiprocess_dir() -> Path | None:
    """The folder of prometheus_client's multiprocess mode, when this process uses it."""
    path = os.environ.get(MULTIPROC_ENV)
    return Path(path) if path else None


class ServerMetrics:
    """What the server counts; :meth:`render` is the ``/metrics`` body."""

    def __init__(self) -> None:
        from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, values

        self.directory = multiprocess_dir()
        if self.directory is not None and values.ValueClass is values.MutexValue:
            raise RuntimeError(f"{MULTIPROC_ENV} was set after prometheus_client was imported")
        self.registry = CollectorRegistry(auto_describe=True)
        where = {"registry": self.registry}
        self.requests = Counter("flair_rec_http_requests", "HTTP requests answered, by route "
                                "and status.", ["route", "status"], **where)
        self.latency = Histogram("flair_rec_http_request_duration_seconds", "Time to answer "
                                 "a request, by route.", ["route"], buckets=LATENCY_BUCKETS,
                                 **where)
        self.stages = Histogram("flair_rec_recommend_stage_seconds", "Time of each stage of "
                                "a recommend call.", ["stage"], buckets=STAGE_BUCKETS, **where)
        self.batch = Histogram("flair_rec_recommend_batch_requests", "Requests answered by "
                               "one recommend call (micro-batching).", buckets=BATCH_BUCKETS,
                               **where)
        self.slates = Counter("flair_rec_recommended_slates", "Slates recommended.", **where)
        self.unknown = Counter("flair_rec_exclude_unknown_ids", "exclude ids the served "
                               "catalog does not hold (ignored).", **where)
        self.log_rows = Counter("flair_rec_log_rows", "Log rows written (logged) or lost "
                                "(dropped), by log.", ["log", "outcome"], **where)
        self.log_pending = Gauge("flair_rec_log_rows_pending", "Log rows buffered, not yet in "
                                 "a visible part.", ["log"], multiprocess_mode="livesum",
                                 **where)
        self.model = Gauge("flair_rec_model_info", "The bundle version served (1) or served "
                           "before a reload (0).", ["model_version", "index_version", "agent"],
                           multiprocess_mode="livemax", **where)
        self.reloads = Counter("flair_rec_bundle_reloads", "Bundle reloads, by outcome.",
                               ["outcome"], **where)
        for outcome in ("ok", "failed"):
            self.reloads.labels(outcome)
        self._model: tuple[str, str, str] | None = None

    def set_model(self, *, model_version: str, index_version: str, agent: str) -> None:
        """The bundle version this worker serves from now on (start-up, reload)."""
        if self._model is not None:
            self.model.labels(*self._model).set(0)
        self._model = (model_version, index_version, agent)
        self.model.labels(*self._model).set(1)

    def observe_reload(self, *, ok: bool) -> None:
        self.reloads.labels("ok" if ok else "failed").inc()

    def route(self, path: str) -> str:
        """A known route or ``other`` (unknown paths must not grow the label set)."""
        return path if path in ROUTES else "other"

    def observe_request(self, path: str, status: int, seconds: float) -> None:
        route = self.route(path)
        self.requests.labels(route, str(int(status))).inc()
        self.latency.labels(route).observe(seconds)

    def observe_recommend(self, requests: int, slates: int, unknown: int,
                          stages: dict[str, float]) -> None:
        """One recommend call: ``requests`` answered, ``slates`` in all, ``unknown`` exclude
        ids ignored, seconds per stage."""
        self.batch.observe(requests)
        self.slates.inc(slates)
        if unknown:
            self.unknown.inc(unknown)
        for stage, seconds in stages.items():
            self.stages.labels(stage).observe(seconds)

    def log_counter(self, log: str):
        """``(logged, dropped, pending)`` callbacks of one log (``decision``, ``feedback``)."""
        logged = self.log_rows.labels(log, "logged")
        dropped = self.log_rows.labels(log, "dropped")
        pending = self.log_pending.labels(log)
        return logged.inc, dropped.inc, pending.set

    def stop(self) -> None:
        """This worker stops serving: its live gauges leave the totals."""
        if self.directory is not None:
            from prometheus_client import multiprocess

            multiprocess.mark_process_dead(os.getpid(), str(self.directory))

    def render(self) -> bytes:
        """The text exposition of every server process's samples."""
        from prometheus_client import CollectorRegistry, generate_latest
        from prometheus_client.multiprocess import MultiProcessCollector

        if self.directory is None:
            registry = self.registry
            pids = [os.getpid()]
        else:
            registry = CollectorRegistry()
            MultiProcessCollector(registry, path=str(self.directory))
            pids = self._worker_pids()
        return generate_latest(registry) + _process_metrics(pids)

    def _worker_pids(self) -> list[int]:
        """The live worker processes that wrote samples (the supervisor's are the zeros of
        the app it opened to check the bundle before starting them)."""
        import psutil

        pids = set()
        for path in self.directory.glob("*.db"):
            match = _PID_FILE.search(path.name)
            if match:
                pids.add(int(match.group(1)))
        supervisor = os.environ.get(SUPERVISOR_ENV, "")
        pids.discard(int(supervisor) if supervisor.isdigit() else -1)  # it checked, not served
        return sorted(pid for pid in pids if psutil.pid_exists(pid))


def _process_metrics(pids: list[int]) -> bytes:
    """``process_*{pid}`` of each serving process and of their supervisor (``flair-rec serve
    --workers N`` names itself in ``FLAIR_REC_SERVE_SUPERVISOR``), in the text format."""
    import psutil

    supervisor = os.environ.get(SUPERVISOR_ENV, "")
    everyone = sorted(set(pids) | ({int(supervisor)} if supervisor.isdigit() else set()))
    procs = []
    for pid in everyone:
        try:
            procs.append(psutil.Process(pid))
        except psutil.Error:
            continue
    families = {
        "process_cpu_seconds_total": ("counter", "User and system CPU time, in seconds."),
        "process_resident_memory_bytes": ("gauge", "Resident memory, in bytes."),
        "process_open_fds": ("gauge", "Open file descriptors."),
        "process_start_time_seconds": ("gauge", "Start time since the epoch, in seconds."),
    }
    samples: dict[str, list[str]] = {name: [] for name in families}
    for proc in procs:
        try:
            with proc.oneshot():
                times = proc.cpu_times()
                values = {"process_cpu_seconds_total": times.user + times.system,
                          "process_resident_memory_bytes": proc.memory_info().rss,
                          "process_open_fds": proc.num_fds(),
                          "process_start_time_seconds": proc.create_time()}
        except psutil.Error:
            continue
        for name, value in values.items():
            samples[name].append(f'{name}{{pid="{proc.pid}"}} {float(value)!r}')
    lines = []
    for name, (kind, text) in families.items():
        lines += [f"# HELP {name} {text}", f"# TYPE {name} {kind}", *samples[name]]
    lines += ["# HELP flair_rec_workers Server processes that answer requests.",
              "# TYPE flair_rec_workers gauge", f"flair_rec_workers {len(pids)}"]
    return ("\n".join(lines) + "\n").encode()
