"""Run ``flair-rec`` commands as child processes.

Pipelines and experiment grids drive the same CLI a user types, one process
per step or run: each child owns its thread pools (torch, faiss, onnxruntime
set to one thread where the caller asks), a crash in one run cannot take the
grid down, and the CLI contract (docs/cli.md) is the only interface they need.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any


@dataclass(frozen=True)
class CommandResult:
    """What one ``flair-rec`` subprocess did: its argv, exit code and captured output."""

    args: tuple[str, ...]
    returncode: int
    stdout: str
    stderr: str

    @property
    def error_line(self) -> str:
        """The last non-empty line of stderr (the CLI's one-line ``error: ...``)."""
        for line in reversed(self.stderr.strip().splitlines()):
            if line.strip():
                return line.strip()
        return f"exit code {self.returncode}"


def flair_rec_command(args: Sequence[str]) -> list[str]:
    """The argv that runs ``flair-rec ARGS`` with this interpreter."""
    return [sys.executable, "-m", "flair_rec.cli.main", *[str(a) for a in args]]


def child_environment(threads: int = 1) -> dict[str, str]:
    """Environment for a child run: one OpenMP/MKL thread unless told otherwise."""
    env = dict(os.environ)
    env["OMP_NUM_THREADS"] = str(threads)
    env["MKL_NUM_THREADS"] = str(threads)
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


def run_flair_rec(
    args: Sequence[str],
    *,
    threads: int = 1,
    log_file: Path | None = None,
    cwd: Path | None = None,
    stream: Callable[[str], None] | None = None,
) -> CommandResult:
    """Run ``flair-rec ARGS`` to completion, capturing its output (kept in ``log_file``).

    ``stream``: called with each line the child prints (stdout or stderr) as it prints
    it, so a pipeline or experiment shows its children's progress while they run.
    """
    argv = flair_rec_command(args)
    if stream is None:
        completed = subprocess.run(
            argv,
            capture_output=True,
            text=True,
            env=child_environment(threads),
            cwd=cwd,
            stdin=subprocess.DEVNULL,
            check=False,
        )
    else:
        completed = _run_streaming(argv, threads=threads, cwd=cwd, stream=stream)
    if log_file is not None:
        from flair_rec.utils import atomic_write_text

        atomic_write_text(
            log_file,
            f"$ flair-rec {' '.join(map(str, args))}\n"
            f"--- stdout ---\n{completed.stdout}\n--- stderr ---\n{completed.stderr}\n"
            f"--- exit {completed.returncode} ---\n"
        )
    return CommandResult(tuple(argv), completed.returncode, completed.stdout, completed.stderr)


def _run_streaming(argv: list[str], *, threads: int, cwd: Path | None,
                   stream: Callable[[str], None]) -> subprocess.CompletedProcess:
    """``subprocess.run`` with both pipes read line by line and forwarded to ``stream``."""
    process = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True, env=child_environment(threads), cwd=cwd,
                               stdin=subprocess.DEVNULL, bufsize=1)
    captured: dict[str, list[str]] = {"stdout": [], "stderr": []}

    def pump(name: str, pipe) -> None:
        for line in pipe:
            captured[name].append(line)
            stream(line.rstrip("\n"))
        pipe.close()

    readers = [threading.Thread(target=pump, args=(name, getattr(process, name)), daemon=True)
               for name in ("stdout", "stderr")]
    for reader in readers:
        reader.start()
    returncode = process.wait()
    for reader in readers:
        reader.join()
    return subprocess.CompletedProcess(argv, returncode, "".join(captured["stdout"]),
                                       "".join(captured["stderr"]))


def set_args(values: dict[str, Any]) -> list[str]:
    """``--set key=value`` arguments, values written as TOML literals."""
    args: list[str] = []
    for key, value in sorted(values.items()):
        args += ["--set", f"{key}={_toml_literal(value)}"]
    return args


def _toml_literal(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_literal(v) for v in value) + "]"
    return str(value)
