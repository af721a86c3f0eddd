"""Kills at every write: each command below is run once per commit it makes (a rename, a
folder swap, an fsync) and killed with SIGKILL just after that commit
(``tests/faults/sitecustomize.py``); after every kill, what is on disk must be the previous
state or the new one, whole, and the next run of the command must finish.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

pytest.importorskip("torch")

from support.bundles import DIM, make_tiny_bundle  # noqa: E402
from support.cli import run_cli  # noqa: E402

from flair_rec.bundle_update import update_bundle  # noqa: E402
from flair_rec.catalog import synthesize_catalog, write_table  # noqa: E402
from flair_rec.errors import BundleError, LogError  # noqa: E402
from flair_rec.folder_swap import recover, writer_lock  # noqa: E402
from flair_rec.logs import FEEDBACK_SCHEMA, DecisionLogWriter, open_decisions  # noqa: E402
from flair_rec.serving import load_bundle  # noqa: E402

FAULTS = Path(__file__).parent / "faults"
NUM_ITEMS = 60


def flair_rec(*args, env: dict | None = None, timeout: float = 120
              ) -> subprocess.CompletedProcess:
    """``flair-rec ARGS`` in a child (to be killed at a commit by ``faults/sitecustomize``;
    ``run_cli`` runs the commands that are not killed in this process)."""
    return subprocess.run([sys.executable, "-m", "flair_rec.cli.main", *map(str, args)],
                          capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, "OMP_NUM_THREADS": "1", **(env or {})})


def kill_at_each_write(args: list, *, reset: Callable[[], None],
                       check: Callable[[int], None], env: dict | None = None,
                       most: int = 40) -> int:
    """Run ``flair-rec ARGS`` killed after its 1st, 2nd, ... commit until it finishes on
    its own; ``reset()`` restores the starting state before each run and ``check(n)`` looks
    at what the run killed at commit ``n`` left. Returns how many commits the command
    makes."""
    for n in range(1, most + 1):
        reset()
        done = flair_rec(*args, env={"PYTHONPATH": str(FAULTS), "FLAIR_REC_KILL_AT": str(n),
                                     **(env or {})})
        if done.returncode == 0:
            assert n > 1, "the command made no commit to kill it at"
            return n - 1
        assert done.returncode == -signal.SIGKILL, (n, done.stderr)
        check(n)
    raise AssertionError(f"still not finished after {most} kills")


# ----------------------------------------------------------------------------- bundles


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    """A tiny bundle and 5 items to add to it."""
    root = tmp_path_factory.mktemp("pristine")
    make_tiny_bundle(root / "b", num_items=NUM_ITEMS)
    rng = np.random.default_rng(1)
    table = pa.table({"item_id": pa.array(np.arange(500, 505)),
                      "embedding": pa.FixedSizeListArray.from_arrays(
                          pa.array(rng.random(5 * DIM, dtype=np.float32)), DIM)})
    write_table(table, root / "new.parquet")
    return root


def _whole_bundle_at(path: Path, before: str) -> str:
    """``"old"`` or ``"new"``: the version ``path`` holds, every file checked."""
    bundle = load_bundle(path)  # verifies every part's sha256
    if bundle.manifest.index_version == before:
        assert bundle.manifest.num_items == NUM_ITEMS
        return "old"
    assert bundle.manifest.num_items == NUM_ITEMS + 5 and 504 in bundle.item_ids
    return "new"


@pytest.mark.parametrize("exchange", [True, False], ids=["exchange", "two-renames"])
def test_in_place_update_killed_at_each_write_keeps_a_whole_bundle(pristine, tmp_path,
                                                                   exchange):
    bundle = tmp_path / "b"
    before = load_bundle(pristine / "b").manifest.index_version
    seen: set[str] = set()

    def reset() -> None:
        for entry in tmp_path.iterdir():
            shutil.rmtree(entry) if entry.is_dir() else entry.unlink()
        shutil.copytree(pristine / "b", bundle)

    def check(n: int) -> None:
        if bundle.exists():  # with the exchange: always
            seen.add(_whole_bundle_at(bundle, before))
        else:  # killed between the two renames: the previous version waits beside it
            assert not exchange, f"killed at commit {n}: no bundle at {bundle}"
            (old,) = tmp_path.glob(".b.old-*")
            assert _whole_bundle_at(old, before) == "old"
            seen.add("missing")
        # the next writer puts back what the killed one left (and removes the rest)
        if not bundle.exists() or _whole_bundle_at(bundle, before) == "old":
            update_bundle(bundle, add=pristine / "new.parquet")
        else:
            with writer_lock(bundle):  # recovers what the killed writer left
                pass
        assert _whole_bundle_at(bundle, before) == "new"
        assert sorted(p.name for p in tmp_path.iterdir()) == [".b.lock", "b"]

    commits = kill_at_each_write(
        ["bundle", "update", bundle, "--add", pristine / "new.parquet"], reset=reset,
        check=check, env={} if exchange else {"FLAIR_REC_NO_EXCHANGE": "1"})
    assert commits >= 3  # the manifest's fsync and rename, the swap
    assert "old" in seen and "new" in seen
    assert ("missing" in seen) == (not exchange)


def test_export_puts_back_the_version_a_killed_swap_left(pristine, tmp_path):
    """Before this fix, the next export to B deleted ``.B.old-PID`` for good."""
    bundle = tmp_path / "b"
    shutil.copytree(pristine / "b", bundle)
    before = load_bundle(bundle).manifest.index_version
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()  # a process id that is no longer alive: the killed writer's
    os.replace(bundle, tmp_path / f".b.old-{gone.pid}")
    (tmp_path / f".b.pid{gone.pid}-x.tmp").mkdir()  # its half-written new version
    with pytest.raises(BundleError, match="already exists"):
        make_tiny_bundle(bundle, num_items=NUM_ITEMS, seed=3)
    assert _whole_bundle_at(bundle, before) == "old"  # put back, then not overwritten
    assert sorted(p.name for p in tmp_path.iterdir()) == [".b.lock", "b"]
    make_tiny_bundle(bundle, num_items=NUM_ITEMS, seed=3, overwrite=True)
    assert load_bundle(bundle).manifest.index_version != before


def test_recover_leaves_a_live_writer_alone(pristine, tmp_path):
    bundle = tmp_path / "b"
    shutil.copytree(pristine / "b", tmp_path / f".b.old-{os.getppid()}")  # a live process
    assert recover(bundle) == [] and not bundle.exists()


# ----------------------------------------------------------------------------- logs


def _served(root: Path, decisions: int = 30) -> tuple[Path, Path]:
    """A served decision log and its feedback log, as a server writes them."""
    now = 1.7e9
    with DecisionLogWriter(root / "served", shared=True) as writer:
        writer.write({"request_id": [f"r{i}" for i in range(decisions)],
                      "slate_ids": np.arange(decisions)[:, None], "slate_pscore": 0.5,
                      "state": np.zeros((decisions, 2), np.float32),
                      "timestamp": now + np.arange(decisions)})
    with DecisionLogWriter(root / "feedback", shared=True, schema=FEEDBACK_SCHEMA) as writer:
        writer.write({"request_id": [f"r{i}" for i in range(0, decisions, 2)],
                      "reward": 1.0, "timestamp": now})
    return root / "served", root / "feedback"


def test_logs_join_killed_at_each_write_is_refused_or_whole(tmp_path):
    served, feedback = _served(tmp_path)
    out = tmp_path / "joined"
    outcomes: set[str] = set()

    def reset() -> None:
        shutil.rmtree(out, ignore_errors=True)

    def check(n: int) -> None:
        if not out.exists() or not any(out.glob("part-*.parquet")):
            outcomes.add("nothing")
            return
        try:
            table = open_decisions(out).to_table()
        except LogError as exc:
            assert "incomplete decision log" in str(exc) and "did not finish" in str(exc)
            if "refused" not in outcomes:  # the CLI readers say so in one line
                done = run_cli("logs", "export", "--logs", out, "--out",
                               tmp_path / "long.parquet", "--format", "long")
                assert done.returncode == 1 and done.stderr.count("\n") == 1, done.stderr
                assert "incomplete decision log" in done.stderr
                assert "logs join" in done.stderr  # names the command that did not finish
            outcomes.add("refused")
        else:  # a log the readers accept holds every decision
            assert table.num_rows == 30
            assert sorted(table.column("reward").to_pylist()) == [0.0] * 15 + [1.0] * 15
            outcomes.add("whole")

    kill_at_each_write(["logs", "join", "--decisions", served, "--feedback", feedback,
                        "--out", out], reset=reset, check=check)
    assert outcomes == {"nothing", "refused", "whole"}


# ----------------------------------------------------------------------------- index folders


def test_catalog_index_killed_at_each_write_keeps_one_whole_index(tmp_path):
    items = tmp_path / "items.parquet"
    write_table(synthesize_catalog(80, 4, seed=0), items)
    index = tmp_path / "index"
    first = run_cli("catalog", "index", items, "--out", index)
    assert first.returncode == 0, first.stderr
    before = json.loads((index / "manifest.json").read_text())["created_at"]
    pristine = tmp_path / "pristine"
    shutil.copytree(index, pristine)
    write_table(synthesize_catalog(90, 4, seed=1), items)  # the catalog changed

    def reset() -> None:
        shutil.rmtree(index, ignore_errors=True)
        shutil.copytree(pristine, index)

    def check(n: int) -> None:
        from flair_rec.catalog import ItemIndex

        loaded = ItemIndex.load(index)  # index.faiss agrees with manifest.json
        assert loaded.count in (80, 90), n

    kill_at_each_write(["catalog", "index", items, "--out", index, "--overwrite"],
                       reset=reset, check=check)
    assert json.loads((index / "manifest.json").read_text())["count"] == 90 != before


def test_writer_lock_is_released_by_a_killed_holder(tmp_path):
    holder = subprocess.Popen([sys.executable, "-c", (
        "import sys, time; from flair_rec.folder_swap import writer_lock\n"
        f"with writer_lock({str(tmp_path / 'b')!r}):\n"
        "    print('held', flush=True); time.sleep(60)")], stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "held"
    holder.kill()
    holder.wait()
    with writer_lock(tmp_path / "b"):  # does not wait for the dead holder
        pass
