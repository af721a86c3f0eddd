"""Shared helpers of ``flair_rec.utils`` (each used by several parts, tested once here)."""

from __future__ import annotations

import datetime
import hashlib
import json

import numpy as np
import pytest

from flair_rec.errors import UsageError
from flair_rec.utils import (
    atomic_path,
    atomic_write_json,
    load_benchmark,
    replace_synced,
    sha256_file,
    sha256_files,
)


def test_sha256_files_hashes_the_concatenation(tmp_path):
    first, second = tmp_path / "a.bin", tmp_path / "b.bin"
    first.write_bytes(b"x" * 3000)
    second.write_bytes(b"yz")
    want = hashlib.sha256(b"x" * 3000 + b"yz").hexdigest()
    assert sha256_files(first, second, chunk_size=1024) == want
    assert sha256_file(second) == hashlib.sha256(b"yz").hexdigest()
    assert sha256_files(second, first) != want  # order matters


def test_replace_synced_moves_the_temporary_file(tmp_path):
    tmp, target = tmp_path / ".out.tmp", tmp_path / "out.txt"
    target.write_text("old")
    tmp.write_text("new")
    replace_synced(tmp, target)
    assert target.read_text() == "new" and not tmp.exists()


def test_atomic_path_keeps_the_old_file_on_error(tmp_path):
    target = tmp_path / "file.txt"
    target.write_text("old")
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text("half")
        raise RuntimeError("crash mid-write")
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["file.txt"]  # no temporary left


def test_atomic_write_json_converts_numpy_and_dates(tmp_path):
    path = tmp_path / "x.json"
    atomic_write_json(path, {"a": np.float32(1.5), "b": np.arange(2),
                             "day": datetime.date(2024, 5, 1), "path": tmp_path})
    assert json.loads(path.read_text()) == {"a": 1.5, "b": [0, 1], "day": "2024-05-01",
                                            "path": str(tmp_path)}
    with pytest.raises(TypeError, match="not JSON serialisable: object"):
        atomic_write_json(path, {"bad": object()})


def test_load_benchmark_imports_the_script_or_names_it():
    module = load_benchmark("bench_envs")
    assert callable(module.run) and callable(module.format_table)
    with pytest.raises(UsageError, match="bench_nope.py: benchmark script not found"):
        load_benchmark("bench_nope")


def test_atomic_path_errors_name_the_target_not_the_temporary(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(OSError, match="cannot create its folder") as caught:
        atomic_write_json(blocker / "x.json", {})
    assert caught.value.filename == str(blocker / "x.json")


def test_a_write_past_the_file_size_limit_names_the_file_and_efbig(tmp_path):
    """``ulimit -f 64; flair-rec train``: torch's writer reports a short write as an internal
    error ("unexpected pos ..."), naming neither the file nor EFBIG."""
    import subprocess
    import sys

    pytest.importorskip("torch")
    code = f"""
import resource, sys
import torch
from flair_rec.checkpoints import save_checkpoint
from flair_rec.utils import atomic_path
resource.setrlimit(resource.RLIMIT_FSIZE, (65536, resource.RLIM_INFINITY))
target = {str(tmp_path / "checkpoint.pt")!r}
open(target, "wb").write(b"the previous checkpoint")
try:
    with atomic_path(target) as tmp:
        save_checkpoint(tmp, {{"weights": torch.zeros(100_000)}})
except OSError as exc:
    print(exc.errno, exc.filename, exc.strerror)
"""
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)
    import errno

    number, filename, reason = done.stdout.strip().split(" ", 2)
    assert int(number) == errno.EFBIG and filename == str(tmp_path / "checkpoint.pt"), done
    assert reason.startswith("File too large (EFBIG); the file size limit of this process "
                             "(ulimit -f) is 65536 bytes")
    assert (tmp_path / "checkpoint.pt").read_bytes() == b"the previous checkpoint"
    assert [p.name for p in tmp_path.iterdir()] == ["checkpoint.pt"]  # no temporary left
