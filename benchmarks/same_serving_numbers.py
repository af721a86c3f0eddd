"""Do two checkouts serve, collect and evaluate the same numbers? Seeded runs of each compared.

The training half of a "same numbers" claim is ``benchmarks/same_numbers.py``; this is the
other half. The inputs are made once, by ``--baseline`` (another checkout with its own
``.venv``): two tiny trained runs (RecSim's generated items, and a catalog file with string
ids), their bundles, a catalog update and an Open Bandit Pipeline file. Then each checkout
runs, on those same inputs:

* ``export`` of both runs (the bundles' files and manifests);
* ``collect`` with either exploration pool and with the string-id bundle (the decision logs
  and ``_collect.json``);
* ``evaluate`` of the logs with every estimator, a bootstrap, an epsilon-mixing target and a
  log spanning a catalog update (the JSON reports);
* ``recommend`` of a Parquet of states with epsilon-mixing and exclusions;
* ``serve`` with a decision log and a feedback log, answering one fixed sequence of requests
  (good and bad ones, one at a time, so that the exploration draws come in one order), then
  ``logs join`` and ``logs export`` (obp, obp-slate, long) of what it logged;
* ``bundle update`` (add and retire) and ``logs import``;

and every output is compared value for value: Parquet tables column by column, JSON and
HTTP answers key by key, bundle files byte for byte. Only what must differ between two runs
is left out: wall times and timestamps, the run's folder, and the random per-process token
of served request ids (``<token>-N``: the number ``N`` is compared).

    python benchmarks/same_serving_numbers.py --baseline ../old-checkout [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_serve  # noqa: E402

TINY = [
    "env.slate_size=3", "num_envs=4", "warmup_steps=64",
    "eval_every=0", "eval_episodes=4", "eval_envs=4", "reference_episodes=4",
    "checkpoint_every=0", "buffer_size=2000", "agent.batch_size=32", "agent.actor_hidden=[16]",
    "agent.critic_hidden=[16]", "agent.encoder_dim=8", "agent.selection_hidden=[16]",
    "rows_per_part=100", "diagnostics=false",
]
# keys whose values are wall times, dates or process facts: never the same twice
VOLATILE = {"timings", "seconds", "index_seconds", "exported_at", "at", "updated_at",
            "wall_seconds", "started_at", "finished_at", "pid", "host", "command", "wall",
            "build_seconds", "elapsed_seconds"}
REQUEST_ID = re.compile(r"\b[0-9a-f]{16}-([0-9]+)\b")


class Side:
    """One checkout: its ``flair-rec`` and its output folder."""

    def __init__(self, name: str, checkout: Path, root: Path):
        self.name, self.checkout = name, checkout
        self.program = checkout / ".venv" / "bin" / "flair-rec"
        self.python = checkout / ".venv" / "bin" / "python"
        self.out = root / name

    def run(self, *args: Any, ok: bool = True) -> subprocess.CompletedProcess:
        env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1", "OMP_NUM_THREADS": "1"}
        command = [str(self.program), *(str(a) for a in args)]
        done = subprocess.run(command, capture_output=True, text=True, env=env,
                              cwd=self.out.parent, timeout=900)
        if ok and done.returncode != 0:
            raise SystemExit(f"[{self.name}] {' '.join(command)} failed:\n{done.stderr}")
        return done


# ------------------------------------------------------------------------------ inputs


CATALOGS = """
import numpy as np, pyarrow as pa
from flair_rec.catalog import synthesize_catalog, write_table
for name, n, d in (("int", 80, 6), ("str", 60, 6)):
    table = synthesize_catalog(n, d, seed=3)
    emb = np.asarray(table.column("embedding").combine_chunks().flatten()).reshape(-1, d)
    rows = np.arange(n)
    ids = (pa.array([f"sku-{1000 + 7 * i}" for i in rows]) if name == "str"
           else pa.array([2**62 + 7919 * int(i) for i in rows[::-1]], type=pa.int64()))
    cols = {"sku": ids, **{f"emb_{j}": pa.array(emb[:, j]) for j in range(d)},
            "features": table.column("features")}
    write_table(pa.table(cols), f"{INPUTS}/items-{name}.parquet")
"""
UPDATE = """
import numpy as np, pyarrow as pa, pyarrow.parquet as pq
from flair_rec.catalog import write_table
rng = np.random.default_rng(4)
ids = np.load(f"{INPUTS}/bundle-int/item_ids.npy")
# the int bundle's update: 5 new items, 3 retired
new = rng.random((5, 6)).astype(np.float32)
cols = {"sku": pa.array(np.arange(1000, 1005))}
cols.update({f"emb_{j}": pa.array(new[:, j]) for j in range(6)})
write_table(pa.table(cols), f"{INPUTS}/add.parquet")
with open(f"{INPUTS}/retire.txt", "w") as out:
    out.write(f"{ids[7]}\\n{ids[11]}\\n# a comment\\n{ids[13]}\\n")
for name in ("int", "str"):
    state_dim = int(__import__("json").load(open(f"{INPUTS}/bundle-{name}/manifest.json"))[
        "state_dim"])
    states = np.random.default_rng(7).standard_normal((24, state_dim)).astype(np.float32)
    np.save(f"{INPUTS}/states-{name}.npy", states)
    pq.write_table(pa.table({"state": pa.array(list(states), type=pa.list_(pa.float32()))}),
                   f"{INPUTS}/states-{name}.parquet")
"""


def make_inputs(base: Side, inputs: Path) -> None:
    """The shared inputs, written by the baseline checkout."""
    inputs.mkdir()
    env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1"}
    subprocess.run([str(base.python), "-c", CATALOGS.replace("{INPUTS}", str(inputs))],
                   check=True, env=env)
    sets = [a for s in TINY for a in ("--set", s)]
    for name, seed in (("int", 3), ("str", 5)):
        base.run("train", "--catalog", inputs / f"items-{name}.parquet", "--embedding-cols",
                 "emb_*", "--id-col", "sku", "--steps", 256, "--seed", seed, "--out",
                 inputs / f"run-{name}", "--no-progress", *sets)
        base.run("export", inputs / f"run-{name}", "--out", inputs / f"bundle-{name}")
    subprocess.run([str(base.python), "-c", UPDATE.replace("{INPUTS}", str(inputs))],
                   check=True, env=env)
    base.run("bundle", "update", inputs / "bundle-int", "--add", inputs / "add.parquet",
             "--retire", inputs / "retire.txt", "--out", inputs / "bundle-int-v2")
    shutil.copyfile(base.checkout / "tests" / "fixtures" / "open_bandit" / "random_all.npz",
                    inputs / "random_all.npz")


# ------------------------------------------------------------------------------ runs


def requests_for(inputs: Path, name: str) -> list[tuple[str, str, Any]]:
    """The fixed sequence of HTTP requests sent to the server of bundle ``name``: of the
    bundle's slate size for the int bundle (its log is joined with its feedback, which
    takes one slate size), of several for the string-id one."""
    states = np.load(inputs / f"states-{name}.npy").astype(float)
    ids = np.load(inputs / f"bundle-{name}" / "item_ids.npy")
    if name == "str":
        keys = [f"sku-{1000 + 7 * i}" for i in range(len(ids))]
        exclude, other = keys[:4], keys[10:13]
    else:
        exclude, other = [int(i) for i in ids[:4]], [int(i) for i in ids[10:13]]
    out: list[tuple[str, str, Any]] = [("GET", "/healthz", None), ("GET", "/readyz", None)]
    for row in range(4):
        out.append(("POST", "/v1/recommend", {"state": states[row].tolist(), "user_id": "u1"}))
    out += [
        ("POST", "/v1/recommend", {"states": states[4:10].tolist(), "session_id": "s",
                                   **({"m": 2} if name == "str" else {})}),
        ("POST", "/v1/recommend", {"state": states[10].tolist(), "exclude": exclude}),
        ("POST", "/v1/recommend", {"states": states[11:14].tolist(), "m": 3,
                                   "exclude": [exclude, other, []]}),
        ("POST", "/v1/recommend", {"states": states[19:23].tolist(),
                                   "m": 1 if name == "str" else 3}),
        ("POST", "/v1/recommend", {"states": states[14:18].tolist(), "exclude": other}),
        ("POST", "/v1/recommend", {"state": states[18].tolist()[:-1]}),  # wrong size
        ("POST", "/v1/recommend", {"state": states[18].tolist(), "m": 99}),
        ("POST", "/v1/recommend", {"state": states[18].tolist(), "exclude": [True]}),
        ("POST", "/v1/recommend", {"state": states[18].tolist(), "states": []}),
        ("POST", "/v1/feedback", {"request_id": "@1", "clicks": [1]}),
        ("POST", "/v1/feedback", {"request_id": "@2", "reward": 0.5}),
        ("POST", "/v1/feedback", {"feedback": [{"request_id": "@5", "clicks": [0, 1]},
                                               {"request_id": "@7", "clicks": [1, 1],
                                                "reward": 2.0}]}),
        ("POST", "/v1/feedback", {"request_id": "nope", "clicks": [1]}),
        ("GET", "/v1/metadata", None),
    ]
    return out


def serve(side: Side, inputs: Path, name: str) -> dict[str, Any]:
    """Start ``flair-rec serve``, send the requests one at a time, stop it (SIGTERM)."""
    import httpx

    port = bench_serve._free_port()
    out = side.out / f"serve-{name}"
    env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1", "OMP_NUM_THREADS": "1"}
    server = subprocess.Popen(
        [str(side.program), "serve", str(inputs / f"bundle-{name}"), "--port", str(port),
         "--log-dir", str(out / "log"), "--feedback-dir", str(out / "feedback"),
         "--epsilon", "0.2", "--seed", "5", "--explore-pool",
         "catalog" if name == "int" else "candidates"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)
    answers = []
    try:
        url = f"http://127.0.0.1:{port}"
        if not bench_serve.wait_ready(url, server, timeout=120, request_timeout=2):
            raise SystemExit(f"[{side.name}] server did not start: "
                             f"{server.stderr.read().decode()[-2000:]}")
        token = None
        for method, path, body in requests_for(inputs, name):
            text = json.dumps(body)
            if token is not None:  # "@N": the N-th served request id of this server
                text = re.sub(r'"@([0-9]+)"', rf'"{token}-\1"', text)
            reply = httpx.request(method, url + path, content=text if body else None,
                                  headers={"content-type": "application/json"}, timeout=60)
            data = reply.json()
            if token is None and isinstance(data, dict) and "request_id" in data:
                first = data["request_id"]
                token = (first if isinstance(first, str) else first[0]).split("-")[0]
            answers.append({"request": [method, path, body], "status": reply.status_code,
                            "answer": data})
    finally:
        server.send_signal(signal.SIGTERM)
        server.wait(timeout=60)
    return {"answers": answers}


def run_side(side: Side, inputs: Path) -> None:
    """Every command of the comparison, in checkout ``side``; outputs under ``side.out``."""
    out = side.out
    for name in ("int", "str"):
        side.run("export", inputs / f"run-{name}", "--out", out / f"bundle-{name}")
    bundle, bundle_str = inputs / "bundle-int", inputs / "bundle-str"
    common = ["--episodes", 12, "--num-envs", 4, "--seed", 1]
    items = inputs / "items-int.parquet"
    side.run("collect", bundle, "--out", out / "log-catalog", "--m", 3, "--epsilon", 0.2,
             "--pool", "catalog", "--catalog", items, *common)
    side.run("collect", bundle, "--out", out / "log-candidates", "--m", 2, "--epsilon", 0.3,
             "--pool", "candidates", "--catalog", items, *common)
    side.run("collect", bundle_str, "--out", out / "log-str", "--m", 3, "--epsilon", 0.25,
             "--catalog", inputs / "items-str.parquet", *common)
    side.run("collect", inputs / "run-int", "--out", out / "log-run", "--m", 3, "--epsilon",
             0.1, *common)
    everything = "ips,snips,dm,dr,sndr,switch-dr,dros,iips,rips,cascade-dr"
    evaluations = {
        "eval-catalog": ["--logs", out / "log-catalog", "--policy", bundle, "--estimators",
                         everything, "--bootstrap", 16, "--estimator-param",
                         "switch-dr.lambda=5"],
        "eval-epsilon": ["--logs", out / "log-catalog", "--policy", bundle,
                         "--target-epsilon", 0.1, "--estimators", everything,
                         "--batch-size", 7, "--reservoir", 20],
        "eval-candidates": ["--logs", out / "log-candidates", "--policy", bundle,
                            "--target-epsilon", 0.2, "--target-pool", "candidates"],
        "eval-str": ["--logs", out / "log-str", "--policy", bundle_str, "--estimators",
                     everything],
        "eval-versions": ["--logs", out / "log-catalog", "--policy", inputs / "bundle-int-v2",
                          "--policy-versions", bundle, "--estimators", "ips,dm,dr,iips"],
        "eval-run": ["--logs", out / "log-catalog", "--policy", inputs / "run-int",
                     "--estimators", "ips,dm,dr,rips"],
    }
    for name, args in evaluations.items():
        side.run("evaluate", *args, "--out", out / f"{name}.json")
    ids = np.load(bundle / "item_ids.npy")
    for name, extra in (("int", ["--exclude", f"{ids[3]},{ids[5]},{ids[8]}"]),
                        ("str", ["--exclude", "sku-1000"])):
        done = side.run("recommend", inputs / f"bundle-{name}", "--states",
                        inputs / f"states-{name}.parquet", "--json", "--m", 2, "--epsilon", 0.3,
                        "--seed", 2, *extra)
        (out / f"recommend-{name}.jsonl").write_text(done.stdout)
    for name in ("int", "str"):
        served = serve(side, inputs, name)
        (out / f"serve-{name}.json").write_text(json.dumps(served, indent=1))
        where = out / f"serve-{name}"
        if name == "str":
            continue  # slates of several sizes: logs join takes one
        side.run("logs", "join", "--decisions", where / "log", "--feedback",
                 where / "feedback", "--out", where / "joined")
        side.run("evaluate", "--logs", where / "joined", "--policy", inputs / f"bundle-{name}",
                 "--estimators", "ips,snips,dm,dr", "--out", where / "eval-joined.json")
    for fmt, suffix in (("obp", "npz"), ("obp-slate", "npz"), ("long", "parquet")):
        extra = [] if fmt == "long" else ["--policy", bundle, "--target", bundle]
        side.run("logs", "export", "--logs", out / "log-catalog", "--out",
                 out / f"export-{fmt}.{suffix}", "--format", fmt, *extra)
    shutil.copytree(bundle, out / "bundle-updated")
    side.run("bundle", "update", out / "bundle-updated", "--add", inputs / "add.parquet",
             "--retire", inputs / "retire.txt")
    side.run("logs", "import", inputs / "random_all.npz", "--out", out / "imported")


# ------------------------------------------------------------------------------ compare


def scrub(value: Any, roots: tuple[str, ...]) -> Any:
    """``value`` without what differs between any two runs (module docstring)."""
    if isinstance(value, dict):
        return {k: scrub(v, roots) for k, v in value.items() if k not in VOLATILE}
    if isinstance(value, list):
        return [scrub(v, roots) for v in value]
    if isinstance(value, str):
        for root in roots:
            value = value.replace(root, "<OUT>")
        return REQUEST_ID.sub(lambda m: f"<token>-{m.group(1)}", value)
    return value


def same_table(a: Path, b: Path, roots: tuple[str, str]) -> bool:
    import pyarrow.compute as pc
    import pyarrow.dataset as ds
    import pyarrow.parquet as pq

    x = ds.dataset(a, format="parquet").to_table() if a.is_dir() else pq.read_table(a)
    y = ds.dataset(b, format="parquet").to_table() if b.is_dir() else pq.read_table(b)
    drop = [n for n in ("timestamp",) if n in x.column_names]
    x, y = x.drop_columns(drop), y.drop_columns(drop)
    if x.column_names != y.column_names or x.num_rows != y.num_rows:
        return False
    for name in x.column_names:
        left, right = x.column(name), y.column(name)
        if name == "request_id":
            left, right = (scrub(c.to_pylist(), roots[i:i + 1])
                           for i, c in enumerate((left, right)))
        elif name == "episode_id" and x.column("request_id").null_count < x.num_rows:
            # a served decision's episode_id is (server process id << 32) + request number
            left, right = (pc.bit_wise_and(c, 0xFFFFFFFF) for c in (left, right))
        if left != right if isinstance(left, list) else not left.equals(right):
            return False
    return True


def same_json(a: Path, b: Path, roots: tuple[str, str]) -> bool:
    return scrub(json.loads(a.read_text()), roots[:1]) == scrub(json.loads(b.read_text()),
                                                                roots[1:])


def same_lines(a: Path, b: Path, roots: tuple[str, str]) -> bool:
    left = [scrub(json.loads(line), roots[:1]) for line in a.read_text().splitlines()]
    right = [scrub(json.loads(line), roots[1:]) for line in b.read_text().splitlines()]
    return left == right


def same_npz(a: Path, b: Path, roots: tuple[str, str]) -> bool:
    x, y = np.load(a), np.load(b)
    return sorted(x.files) == sorted(y.files) and all(
        np.array_equal(x[k], y[k], equal_nan=x[k].dtype.kind == "f") for k in x.files)


def same_bundle(a: Path, b: Path, roots: tuple[str, str]) -> bool:
    """Bundle files byte for byte, but for the export time: it is in the ONNX graphs'
    metadata, so in their hashes and the ``policy_version`` digest of the manifest too."""
    names = sorted(p.name for p in a.iterdir())
    if names != sorted(p.name for p in b.iterdir()):
        return False
    for name in names:
        if name == "manifest.json":
            left, right = (scrub(json.loads(p.read_text()), roots[i:i + 1])
                           for i, p in enumerate((a / name, b / name)))
            for manifest in (left, right):
                manifest.pop("policy_version")
                for graph in ("actor.onnx", "selection.onnx"):
                    manifest["files"].pop(graph)
            if left != right:
                return False
        elif name.endswith(".onnx"):
            if _graph(a / name) != _graph(b / name):
                return False
        elif (a / name).read_bytes() != (b / name).read_bytes():
            return False
    return True


def _graph(path: Path) -> bytes:
    """An ONNX file's bytes without the export time (``model_version``, the metadata entry
    ``flair_rec.exported_at``)."""
    import onnx

    model = onnx.load(str(path))
    model.model_version = 0
    kept = [(p.key, p.value) for p in model.metadata_props
            if p.key != "flair_rec.exported_at"]
    del model.metadata_props[:]
    for key, value in kept:
        model.metadata_props.add(key=key, value=value)
    return model.SerializeToString()


def compare(base: Path, this: Path) -> list[tuple[str, bool]]:
    roots = (str(base), str(this))
    rows: list[tuple[str, bool]] = []
    for path in sorted(base.rglob("*")):
        relative = path.relative_to(base)
        other = this / relative
        if path.is_dir():
            if path.name == "feedback" or path.name.startswith(("log", "joined", "imported")):
                rows.append((f"{relative}/ (table)", other.is_dir()
                             and same_table(path, other, roots)))
            elif path.name.startswith("bundle"):
                rows.append((f"{relative}/ (bundle)", other.is_dir()
                             and same_bundle(path, other, roots)))
            continue
        if any(p.name.startswith("bundle") for p in relative.parents):
            continue  # compared as a bundle
        if path.suffix == ".json" and path.name not in ("_log.json",):
            check = same_json
        elif path.suffix == ".jsonl":
            check = same_lines
        elif path.suffix == ".npz":
            check = same_npz
        elif path.suffix == ".parquet" and not any(
                p.name.startswith(("log", "joined", "imported", "feedback"))
                for p in relative.parents):
            check = same_table
        else:
            continue
        rows.append((str(relative), other.is_file() and check(path, other, roots)))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", type=Path, required=True,
                        help="another checkout with its own .venv")
    parser.add_argument("--keep", type=Path, help="keep the inputs and outputs here; when "
                        "it holds them from an earlier run, the inputs and the baseline's "
                        "outputs are reused (only this checkout runs again)")
    args = parser.parse_args()
    this_checkout = Path(__file__).resolve().parents[1]
    root = Path(tempfile.mkdtemp(prefix="same-serving-")) if args.keep is None else args.keep
    root.mkdir(parents=True, exist_ok=True)
    try:
        base = Side("baseline", args.baseline.resolve(), root)
        this = Side("this", this_checkout, root)
        inputs = root / "inputs"
        start = time.perf_counter()
        if not (inputs / "bundle-int-v2").is_dir():
            shutil.rmtree(inputs, ignore_errors=True)
            shutil.rmtree(base.out, ignore_errors=True)
            make_inputs(base, inputs)
        shutil.rmtree(this.out, ignore_errors=True)
        for side in (base, this):
            if not (side.out / "imported").is_dir():
                shutil.rmtree(side.out, ignore_errors=True)
                side.out.mkdir(parents=True)
                run_side(side, inputs)
        rows = compare(base.out, this.out)
        print(f"{this_checkout} against {args.baseline} "
              f"({time.perf_counter() - start:.0f} s)\n")
        print("| output | same |\n|---|---|")
        for name, same in rows:
            print(f"| {name} | {'same' if same else 'DIFFERENT'} |")
        failed = not rows or not all(same for _, same in rows)
        print(f"\n{sum(same for _, same in rows)} of {len(rows)} outputs the same")
    finally:
        if args.keep is None:
            shutil.rmtree(root, ignore_errors=True)
    raise SystemExit(1 if failed else 0)


if __name__ == "__main__":
    main()
