"""``flair-rec`` as the user runs it: in a child process, or in this one through ``main``."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from flair_rec.cli.main import main


def cli(*args: str, cwd: Path | None = None, env: dict | None = None,
        timeout: float = 300) -> subprocess.CompletedProcess:
    """``flair-rec ARGS`` in a child process."""
    return subprocess.run([sys.executable, "-m", "flair_rec.cli.main", *map(str, args)],
                          capture_output=True, text=True, timeout=timeout, cwd=cwd,
                          env={**os.environ, "OMP_NUM_THREADS": "1", **(env or {})})


def one_error_line(done: subprocess.CompletedProcess, *fragments: str) -> str:
    """The single ``error: ...`` line of a failed command (asserts the format)."""
    assert done.returncode != 0, done.stdout + done.stderr
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), done.stderr
    assert "Traceback" not in done.stderr
    for fragment in fragments:
        assert fragment in lines[0], (fragment, lines[0])
    return lines[0]


def run_main(capsys, *argv: str) -> tuple[int, str, str]:
    """Call ``main`` like the console script; returns (exit code, stdout, stderr)."""
    try:
        main(list(argv))
        code = 0
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    captured = capsys.readouterr()
    return code, captured.out, captured.err
