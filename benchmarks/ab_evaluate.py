"""One end-to-end evaluation (IPS + SNIPS + DR through a bundle) as a JSON line, for
interleaving two versions of the code on the same log and machine load.

    python benchmarks/ab_evaluate.py LOG_DIR BUNDLE_DIR LABEL

Run it alternately with the tree under test and with an older tree first on
``PYTHONPATH`` (``git archive COMMIT flair_rec envs serving cli pipelines``, the last four
moved into ``flair_rec/``, as the package's ``package-dir`` maps them).
"""

from __future__ import annotations

import json
import os
import resource
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")


def main(log_dir: str, bundle_dir: str, label: str) -> None:
    from flair_rec.evaluation.streaming import EvaluationConfig, evaluate_log
    from flair_rec.evaluation.targets import BundleTarget
    from flair_rec.threads import configure_threads

    configure_threads(faiss_threads=1)
    target = BundleTarget(bundle_dir)
    config = EvaluationConfig(estimators=("ips", "snips", "dr"))
    load = os.getloadavg()[0]
    cpu, start = time.process_time(), time.perf_counter()
    report = evaluate_log(log_dir, target, config)
    wall, cpu = time.perf_counter() - start, time.process_time() - cpu
    print(json.dumps({
        "code": label, "decisions": report.num_decisions, "seconds": round(wall, 1),
        "decisions_per_s": round(report.num_decisions / wall), "cpu_seconds": round(cpu, 1),
        "load": [round(load, 1), round(os.getloadavg()[0], 1)],
        "ru_maxrss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024),
        **{name: report.estimates[name].value for name in ("ips", "snips", "dr")}}))


if __name__ == "__main__":
    main(*sys.argv[1:4])
