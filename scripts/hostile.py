"""Hostile re-run of issue 30's cases: concurrent and killed writers, output paths that must
not be written, files and values that must be refused, as a hostile user would try them.

Every case runs the real ``flair-rec`` command in a child process on real files (a tiny
trained run, its bundle, served logs) and checks the outcome: the command's result, or one
``error: ...`` line naming the cause (exit code != 0, no traceback), with nothing already
written lost. One line per case, then the tally::

    .venv/bin/python scripts/hostile.py [--only SUBSTRING] [--keep]

Severity is the issue's: ``severe`` (data loss, silent corruption), ``medium``, ``low``.
Cases owned by the serving work (``serving/bundle.py``) are run and reported apart
(``owner: serving``). Not part of ``make test``: a few minutes on 2 cores. The harness (the
child process, the checks, the shared world, the files the cases make) is
``scripts/hostile_kit.py``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from hostile_kit import (
    REPO,
    SkipCase,
    World,
    build_world,
    case,
    commits_of,
    files_of,
    flair_rec,
    items_file,
    killed_after,
    ok,
    one_error_line,
    overflow_catalog,
    print_tally,
    run_cases,
    served_logs,
    three_decision_log,
    tiny_sets,
)

# ----------------------------------------------------------------------------- cases


def _two_updates_at_once(w: World, trial: int) -> None:
    where = w.fresh(f"concurrent-{trial}")
    bundle = w.bundle_copy(where)
    adds = [items_file(where / f"a{i}.parquet", range(1000 * i, 1000 * i + 5), seed=i)
            for i in (1, 2)]
    procs = [subprocess.Popen([sys.executable, "-m", "flair_rec.cli.main", "bundle", "update",
                               str(bundle), "--add", str(add)], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for add in adds]
    for proc in procs:
        _, err = proc.communicate(timeout=180)
        assert proc.returncode == 0, err[-300:]
    from flair_rec.serving import load_bundle

    served = set(load_bundle(bundle).item_ids.tolist())
    assert {1004, 2004} <= served, "an addition of one of the two updates was lost"


@case("severe")
def concurrent_in_place_updates_3_trials(w: World) -> None:
    for trial in range(3):
        _two_updates_at_once(w, trial)


def _kill_each_write_of_update(w: World, exchange: bool) -> None:
    from flair_rec.serving import load_bundle

    where = w.fresh("kill-update")
    add = items_file(where / "new.parquet", range(500, 505))
    more = items_file(where / "more.parquet", range(600, 603), seed=2)
    before = load_bundle(w.bundle).manifest.index_version
    env = {} if exchange else {"FLAIR_REC_NO_EXCHANGE": "1"}
    total = len(commits_of(["bundle", "update", w.bundle_copy(where, "probe"), "--add", add],
                           env))
    for n in range(1, total + 1):
        target = where / f"k{n}"
        target.mkdir()
        bundle = w.bundle_copy(target)
        killed_after(["bundle", "update", bundle, "--add", add], n, env)
        if bundle.exists():
            version = load_bundle(bundle).manifest  # every part's sha256 verified
            assert version.index_version == before or version.num_items == 155, n
        else:
            assert not exchange, f"no bundle after a kill at commit {n}"
            old = list(target.glob(".b.old-*"))
            assert len(old) == 1 and load_bundle(old[0]).manifest.index_version == before
        # the next update of the bundle puts back / removes what the killed one left
        ok(flair_rec("bundle", "update", bundle, "--add", more))
        assert sorted(p.name for p in target.iterdir()) == [".b.lock", "b"], n
        assert 602 in load_bundle(bundle).item_ids


@case("severe")
def update_killed_after_each_write_exchange(w: World) -> None:
    _kill_each_write_of_update(w, exchange=True)


@case("severe")
def update_killed_after_each_write_two_renames(w: World) -> None:
    _kill_each_write_of_update(w, exchange=False)


@case("severe")
def export_after_a_killed_swap_puts_the_bundle_back(w: World) -> None:
    from flair_rec.serving import load_bundle

    where = w.fresh("export-after-kill")
    bundle = w.bundle_copy(where)
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    os.replace(bundle, where / f".b.old-{gone.pid}")
    done = flair_rec("export", w.run, "--out", bundle)
    # the documented line of what recovery did, then the refusal (no --overwrite)
    put_back, refusal = done.stderr.strip().splitlines()
    assert "put back the previous version" in put_back, put_back
    assert done.returncode == 1 and refusal.startswith("error: ") and "already exists" in refusal
    load_bundle(bundle)
    assert not list(where.glob(".b.old-*")), "the previous version was not put back"


@case("severe")
def killed_join_is_refused_by_evaluate(w: World) -> None:
    where = w.fresh("killed-join")
    served, feedback = served_logs(where)
    join = ["logs", "join", "--decisions", served, "--feedback", feedback, "--out",
            where / "joined"]
    commits = commits_of(join[:-1] + [where / "probe"])
    part = next(int(c.split()[0]) for c in commits if " replace " in c and "part-00000" in c)
    killed_after(join, part)
    one_error_line(flair_rec("evaluate", "--logs", where / "joined", "--policy", w.bundle),
                   "incomplete decision log", "logs join")


@case("severe")
def killed_collect_is_refused_by_evaluate(w: World) -> None:
    where = w.fresh("killed-collect")
    collect = ["collect", w.bundle, "--catalog", w.catalog, "--episodes", 4, "--out"]
    commits = commits_of(collect + [where / "probe"])
    part = next(int(c.split()[0]) for c in commits if " replace " in c and "part-0000" in c)
    killed_after(collect + [where / "log"], part)
    one_error_line(flair_rec("evaluate", "--logs", where / "log", "--policy", w.bundle),
                   "incomplete decision log", "collect")


@case("severe")
def killed_train_log_is_refused_then_resumed(w: World) -> None:
    where = w.fresh("killed-train")
    train = ["train", "--catalog", w.catalog, "--steps", 320, "--no-progress", *tiny_sets(),
             "--out"]
    commits = commits_of(train + [where / "probe"])
    first = next(int(c.split()[0]) for c in commits if " replace " in c and "checkpoint.pt" in c)
    killed_after(train + [where / "run"], first)
    one_error_line(flair_rec("evaluate", "--logs", where / "run" / "slates", "--policy", w.bundle),
                   "incomplete decision log", "train --resume")
    ok(flair_rec("train", "--out", where / "run", "--resume", "--no-progress", timeout=600))
    ok(flair_rec("logs", "export", "--logs", where / "run" / "slates", "--format", "long",
                 "--out", where / "long.parquet"))


@case("severe")
def join_of_a_running_servers_open_log(w: World) -> None:
    where = w.fresh("open-log")
    served, feedback = served_logs(where)
    assert json.loads((served / "_log.json").read_text())["state"] == "open"
    ok(flair_rec("logs", "join", "--decisions", served, "--feedback", feedback, "--out",
                 where / "joined"))
    state = json.loads((where / "joined" / "_log.json").read_text())
    assert state["state"] == "complete" and sum(state["parts"].values()) == 40


def _refused_even_with_overwrite(args: list, fragment: str) -> None:
    for extra in ([], ["--overwrite"]):
        one_error_line(flair_rec(*args, *extra), fragment)


@case("severe")
def catalog_index_out_a_bundle_is_refused(w: World) -> None:
    bundle = w.bundle_copy(w.fresh("index-into-bundle"))
    before = files_of(bundle)
    _refused_even_with_overwrite(["catalog", "index", w.catalog, "--out", bundle], "--out")
    assert files_of(bundle) == before


@case("severe")
def catalog_index_out_root_is_refused(w: World) -> None:
    _refused_even_with_overwrite(["catalog", "index", w.catalog, "--out", "/"], "--out /")
    assert not Path("/index.faiss").exists()


@case("severe")
def catalog_synth_out_a_manifest_is_refused(w: World) -> None:
    bundle = w.bundle_copy(w.fresh("synth-over-manifest"))
    before = files_of(bundle)
    _refused_even_with_overwrite(["catalog", "synth", "--items", 10, "--dim", 3, "--out",
                                  bundle / "manifest.json"], "manifest.json")
    assert files_of(bundle) == before


@case("severe")
def overflow_catalog_validate_flags_it(w: World) -> None:
    path = overflow_catalog(w.fresh("overflow"))
    one_error_line(flair_rec("catalog", "validate", path), "row 3", "overflow float32")


@case("severe")
def overflow_catalog_never_indexes_nan(w: World) -> None:
    where = w.fresh("overflow-index")
    path = overflow_catalog(where)
    for norm in ("minmax", "none"):
        one_error_line(flair_rec("catalog", "index", path, "--out", where / f"i-{norm}",
                                 "--normalization", norm), "row 3")
    for norm in ("zscore", "l2"):  # finite, small representations: a sound index
        ok(flair_rec("catalog", "index", path, "--out", where / f"i-{norm}",
                     "--normalization", norm))
        import faiss

        index = faiss.read_index(str(where / f"i-{norm}" / "index.faiss"))
        assert np.isfinite(index.reconstruct_n(0, index.ntotal)).all()


@case("severe")
def catalog_index_killed_after_each_write(w: World) -> None:
    from flair_rec.catalog import ItemIndex, synthesize_catalog, write_table

    where = w.fresh("kill-index")
    other = where / "other.parquet"
    write_table(synthesize_catalog(90, 6, seed=1), other)
    ok(flair_rec("catalog", "index", w.catalog, "--out", where / "probe"))
    total = len(commits_of(["catalog", "index", other, "--out", where / "probe", "--overwrite"]))
    for n in range(1, total + 1):
        index = where / f"i{n}"
        ok(flair_rec("catalog", "index", w.catalog, "--out", index))
        killed_after(["catalog", "index", other, "--out", index, "--overwrite"], n)
        assert ItemIndex.load(index).count in (150, 90), n


# ----------------------------------------------------------------------------- medium


@case("medium")
def join_refuses_repeated_request_ids(w: World) -> None:
    where = w.fresh("dup-ids")
    served, feedback = served_logs(where, shared=False)
    (served / "_log.json").unlink()  # an older server's log
    shutil.copy(served / "part-00000.parquet", served / "part-00001.parquet")
    one_error_line(flair_rec("logs", "join", "--decisions", served, "--feedback", feedback,
                             "--out", where / "joined"), "logged at decision rows")
    assert not (where / "joined").exists()


@case("medium")
def evaluate_refuses_a_fifo_part(w: World) -> None:
    where = w.fresh("fifo")
    ok(flair_rec("collect", w.bundle, "--catalog", w.catalog, "--episodes", 2, "--out",
                 where / "log"))
    (where / "log" / "_log.json").unlink()
    os.mkfifo(where / "log" / "part-00009.parquet")
    start = time.monotonic()
    one_error_line(flair_rec("evaluate", "--logs", where / "log", "--policy", w.bundle,
                             timeout=60), "not a regular file")
    assert time.monotonic() - start < 60


@case("medium")
def logs_export_obp_refuses_nan_pscore(w: World) -> None:
    where = w.fresh("obp-nan")
    log = three_decision_log(where, "log", slate_pscore=[0.5, np.nan, 0.5])
    one_error_line(flair_rec("logs", "export", "--logs", log, "--format", "obp", "--policy",
                             w.bundle, "--out", where / "bf.npz"), "slate_pscore", "nan")
    assert not (where / "bf.npz").exists()


@case("medium")
def logs_export_obp_slate_refuses_nan_reward(w: World) -> None:
    where = w.fresh("obp-slate-nan")
    log = three_decision_log(where, "log", reward=[1.0, np.nan, 0.0])
    one_error_line(flair_rec("logs", "export", "--logs", log, "--format", "obp-slate",
                             "--policy", w.bundle, "--out", where / "bf.npz"), "reward", "nan")


@case("medium")
def logs_export_long_refuses_null_rewards(w: World) -> None:
    where = w.fresh("long-null")
    log = three_decision_log(where, "log", reward=[1.0, None, 0.0])
    one_error_line(flair_rec("logs", "export", "--logs", log, "--format", "long", "--out",
                             where / "long.parquet"), "reward", "null")


@case("medium")
def logs_export_long_never_overwrites_its_input(w: World) -> None:
    where = w.fresh("long-self")
    log = three_decision_log(where, "log")
    before = (log / "part-00000.parquet").read_bytes()
    one_error_line(flair_rec("logs", "export", "--logs", log, "--format", "long", "--out",
                             log / "part-00000.parquet"), "inside the log folder")
    assert (log / "part-00000.parquet").read_bytes() == before


@case("medium")
def export_refuses_nan_weights(w: World) -> None:
    import torch

    from flair_rec.checkpoints import save_checkpoint
    from flair_rec.training.run_folder import read_run_checkpoint

    where = w.fresh("nan-weights")
    run = Path(shutil.copytree(w.run, where / "run"))
    state = read_run_checkpoint(run / "checkpoint.pt")

    def poison(value):
        if isinstance(value, torch.Tensor) and value.is_floating_point():
            return torch.full_like(value, float("nan"))
        return {k: poison(v) for k, v in value.items()} if isinstance(value, dict) else value

    state["agent"] = poison(state["agent"])
    save_checkpoint(run / "checkpoint.pt", state)
    one_error_line(flair_rec("export", run, "--out", where / "b"), "non-finite")
    assert not (where / "b").exists()


@case("medium")
def agent_k_beyond_the_catalog_is_refused_at_start(w: World) -> None:
    where = w.fresh("k2000")
    start = time.monotonic()
    one_error_line(flair_rec("train", "--set", "agent.k=2000", "--set", "env.num_items=1000",
                             "--out", where / "r"), "agent.k = 2000", "1000 items")
    one_error_line(flair_rec("train", "--catalog", w.catalog, "--set", "agent.k=151", "--out",
                             where / "r"), "agent.k = 151", "150 items")
    assert time.monotonic() - start < 60 and not (where / "r").exists()


@case("medium")
def agent_k_1e20_is_one_line(w: World) -> None:
    where = w.fresh("k1e20")
    one_error_line(flair_rec("train", "--set", "agent.k=100000000000000000000", "--out",
                             where / "r"), "agent.k", "out of range")


@case("medium")
def train_past_ulimit_f_names_the_file_and_efbig(w: World) -> None:
    where = w.fresh("ulimit")
    args = " ".join(f"'{a}'" for a in ["train", "--catalog", w.catalog, "--steps", "320",
                                       "--out", where / "r", "--no-progress", *tiny_sets()])
    done = subprocess.run(["sh", "-c", f"ulimit -f 64; exec '{sys.executable}' -m "
                                       f"flair_rec.cli.main {args}"],
                          capture_output=True, text=True, timeout=300)
    line = one_error_line(done, "File too large (EFBIG)", str(where / "r"))
    assert "ulimit -f" in line


@case("medium")
def empty_npy_part_is_named(w: World) -> None:
    where = w.fresh("empty-npy")
    run = Path(shutil.copytree(w.run, where / "run"))
    (run / "item_ids.npy").write_bytes(b"")
    for extra in ([], ["--debug"]):
        done = flair_rec(*extra, "export", run, "--out", where / "b")
        assert done.returncode == 1 and "item_ids.npy" in done.stderr, done.stderr[-300:]
        assert done.stderr.strip() != "aborted"


@case("medium")
def join_refuses_mixed_slate_sizes(w: World) -> None:
    from flair_rec.logs import DecisionLogWriter

    where = w.fresh("mixed-m")
    served, feedback = served_logs(where, m=2)
    with DecisionLogWriter(served, shared=True) as writer:
        writer.write({"request_id": ["x1"], "slate_ids": np.array([[1, 2, 3]]),
                      "state": np.zeros((1, 6), np.float32), "timestamp": 1.7e9})
    one_error_line(flair_rec("logs", "join", "--decisions", served, "--feedback", feedback,
                             "--out", where / "joined"), "slate of 3 items", "one of 2")
    assert not (where / "joined").exists()


# ----------------------------------------------------------------------------- low


@case("low")
def negative_seeds_name_the_option(w: World) -> None:
    where = w.fresh("seeds")
    for args in (["catalog", "synth", "--items", 5, "--dim", 2, "--out", where / "x.parquet"],
                 ["collect", w.bundle, "--catalog", w.catalog, "--out", where / "log"],
                 ["evaluate", "--logs", where, "--policy", w.bundle],
                 ["catalog", "search", where, "--catalog", w.catalog, "--random-queries", 1]):
        one_error_line(flair_rec(*args, "--seed", -1), "--seed")
    one_error_line(flair_rec("train", "--seed", -1, "--out", where / "r"), "seed = -1")


@case("low")
def items_of_23_digits_name_the_option(w: World) -> None:
    where = w.fresh("items")
    one_error_line(flair_rec("catalog", "synth", "--items", "1" * 23, "--dim", 3, "--out",
                             where / "x.parquet"), "'--items'")


@case("low")
def experiment_budget_nan_and_workers_0(w: World) -> None:
    config = REPO / "pipelines" / "configs" / "recsim.toml"
    where = w.fresh("experiment")
    one_error_line(flair_rec("experiment", "run", config, "--budget", "nan", "--dry-run",
                             "--out", where / "e"), "--budget nan")
    one_error_line(flair_rec("experiment", "run", config, "--workers", 0, "--dry-run", "--out",
                             where / "e"), "'--workers'")


@case("low")
def bogus_env_id_names_the_key(w: World) -> None:
    where = w.fresh("env-id")
    one_error_line(flair_rec("train", "--set", "run.env_id=Bogus-v9", "--out", where / "r"),
                   "env_id = 'Bogus-v9'", "not a registered environment")


@case("low")
def steps_1e30_is_refused(w: World) -> None:
    where = w.fresh("steps")
    one_error_line(flair_rec("train", "--steps", 10**30, "--out", where / "r"),
                   "run.steps", "out of range")


@case("low")
def deep_and_huge_catalog_json_are_one_line(w: World) -> None:
    where = w.fresh("catalog-json")
    for name, text in (("deep", "[" * 100_000 + "]" * 100_000),
                       ("digits", '{"num_items": ' + "9" * 5000 + "}")):
        run = Path(shutil.copytree(w.run, where / name))
        (run / "catalog.json").write_text(text)
        one_error_line(flair_rec("export", run, "--out", where / f"b-{name}"), "catalog.json")


@case("low", owner="serving")
def deep_manifest_json_is_one_line(w: World) -> None:
    bundle = w.bundle_copy(w.fresh("deep-manifest"))
    (bundle / "manifest.json").write_text("[" * 100_000 + "]" * 100_000)
    one_error_line(flair_rec("recommend", bundle, "--state", ",".join(["0.1"] * 6)),
                   "manifest.json")


@case("low", owner="serving")
def manifest_integer_of_5000_digits_is_one_line(w: World) -> None:
    bundle = w.bundle_copy(w.fresh("digits-manifest"))
    text = (bundle / "manifest.json").read_text()
    manifest = json.loads(text)
    text = text.replace(f'"num_items": {manifest["num_items"]}', '"num_items": ' + "9" * 5000)
    (bundle / "manifest.json").write_text(text)
    one_error_line(flair_rec("recommend", bundle, "--state", ",".join(["0.1"] * 6)),
                   "manifest.json")


@case("low", owner="serving")
def blank_manifest_digests_keep_verification(w: World) -> None:
    bundle = w.bundle_copy(w.fresh("blank-digests"))
    manifest = json.loads((bundle / "manifest.json").read_text())
    manifest.update(files={}, policy_version="", index_version="", representations_sha256="")
    (bundle / "manifest.json").write_text(json.dumps(manifest))
    with open(bundle / "representations.npy", "r+b") as handle:  # a changed part
        handle.seek(-4, 2)
        handle.write(b"\x00\x00\x80\x7f")
    one_error_line(flair_rec("recommend", bundle, "--state", ",".join(["0.1"] * 6)))


@case("low")
def export_on_a_full_disk_names_the_bundle(w: World) -> None:
    if shutil.which("unshare") is None or subprocess.run(
            ["unshare", "-Urm", "true"], capture_output=True).returncode:
        raise SkipCase("needs user + mount namespaces (unshare -Urm)")
    full = w.fresh("full")
    done = subprocess.run(["unshare", "-Urm", "sh", "-c",
                           f"mount -t tmpfs -o size=64k tmpfs '{full}' && exec "
                           f"'{sys.executable}' -m flair_rec.cli.main export '{w.run}' --out "
                           f"'{full}/b'"], capture_output=True, text=True, timeout=300)
    one_error_line(done, f"{full}/b", "No space left on device (ENOSPC)")


@case("low")
def dictionary_encoded_string_ids_are_read(w: World) -> None:
    where = w.fresh("dict-ids")
    emb = pa.FixedSizeListArray.from_arrays(pa.array(np.random.default_rng(0).random(
        40, dtype=np.float32)), 4)
    ids = pa.array([f"sku-{i}" for i in range(10)]).dictionary_encode()
    pq.write_table(pa.table({"item_id": ids, "embedding": emb}), where / "d.parquet")
    done = flair_rec("catalog", "validate", where / "d.parquet")
    ok(done)
    assert "ids=string" in done.stdout
    ok(flair_rec("catalog", "index", where / "d.parquet", "--out", where / "i"))


@case("low")
def bundle_update_through_a_symlink_keeps_the_link(w: World) -> None:
    from flair_rec.serving import load_bundle

    where = w.fresh("symlink")
    bundle = w.bundle_copy(where)
    link = where / "current"
    link.symlink_to(bundle, target_is_directory=True)
    ok(flair_rec("bundle", "update", link, "--add", items_file(where / "n.parquet", [777])))
    assert link.is_symlink() and 777 in load_bundle(bundle).item_ids


@case("low")
def m1_candidates_agree_with_the_docs(w: World) -> None:
    """Docs and rule agree: for m = 1 an item several queries find is listed once per query."""
    import torch

    from flair_rec.export import write_bundle
    from flair_rec.serving import Recommender

    class SameQuery(torch.nn.Module):
        def forward(self, state):  # four queries at one point (zero states): one item
            return 0.5 + 1e-3 * torch.tanh(state.sum(dim=1))[:, None, None].expand(-1, 4, 3)

    class Score(torch.nn.Module):
        def forward(self, state, items):
            return items.sum(dim=-1) + 1e-3 * torch.tanh(state.sum(dim=1, keepdim=True))

    where = w.fresh("m1")
    reps = np.random.default_rng(0).random((20, 3), dtype=np.float32)
    write_bundle(where / "b", retrieval=SameQuery(), selection=Score(), state_dim=2,
                 item_ids=np.arange(20), representations=reps, agent="tiny", k=4, m=1)
    rec = Recommender(where / "b").recommend(np.zeros((1, 2), np.float32), m=1)
    assert len(set(rec.candidate_ids[0].tolist())) == 1 and len(rec.candidate_ids[0]) == 4
    docs = (REPO / "docs" / "bundle.md").read_text()
    assert "listed once per query" in docs and "kept once" not in docs


# a few of issue 12's kind, to see nothing regressed around the changes


@case("medium")
def truncated_part_is_one_line(w: World) -> None:
    where = w.fresh("truncated")
    ok(flair_rec("collect", w.bundle, "--catalog", w.catalog, "--episodes", 2, "--out",
                 where / "log"))
    part = where / "log" / "part-00000.parquet"
    part.write_bytes(part.read_bytes()[:200])
    one_error_line(flair_rec("evaluate", "--logs", where / "log", "--policy", w.bundle),
                   "part-00000.parquet")


@case("medium")
def bundle_update_refusal_leaves_the_bundle(w: World) -> None:
    where = w.fresh("update-refused")
    bundle = w.bundle_copy(where)
    before = files_of(bundle)
    one_error_line(flair_rec("bundle", "update", bundle, "--add",
                             items_file(where / "n.parquet", [3])), "already in bundle")
    assert files_of(bundle) == before


@case("low")
def evaluate_on_a_complete_collect_log_runs(w: World) -> None:
    where = w.fresh("evaluate-ok")
    ok(flair_rec("collect", w.bundle, "--catalog", w.catalog, "--episodes", 4, "--out",
                 where / "log"))
    assert json.loads((where / "log" / "_log.json").read_text())["state"] == "complete"
    ok(flair_rec("evaluate", "--logs", where / "log", "--policy", w.bundle))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", default="", help="run only cases whose name contains this")
    parser.add_argument("--keep", action="store_true", help="keep the work folder")
    args = parser.parse_args()
    root = Path(tempfile.mkdtemp(prefix="flair-rec-hostile-"))
    start = time.monotonic()
    try:
        world = build_world(root)
        print(f"world ready in {time.monotonic() - start:.0f} s ({root})", flush=True)
        results = run_cases(world, args.only)
    finally:
        if not args.keep:
            shutil.rmtree(root, ignore_errors=True)
    print_tally(results)
    print(f"total {time.monotonic() - start:.0f} s")
    sys.exit(0 if all(r.outcome != "FAIL" for r in results if r.owner == "reliability") else 1)


if __name__ == "__main__":
    main()
