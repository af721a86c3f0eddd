"""Shared pytest set-up: deliberate thread counts so torch, faiss and
onnxruntime do not oversubscribe the 2-core machine."""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from flair_rec.threads import configure_threads  # noqa: E402

configure_threads(torch_threads=1, faiss_threads=1)


import contextlib  # noqa: E402
import io  # noqa: E402
from dataclasses import dataclass  # noqa: E402

import pytest  # noqa: E402


@dataclass
class CliResult:
    exit_code: int
    output: str  # stdout and stderr together


@pytest.fixture
def cli():
    """Run ``flair-rec ARGS`` in this process as the console script does (``main``: one-line
    errors, exit codes); returns the exit code and everything it printed."""
    from flair_rec.cli.main import main

    def run(*args) -> CliResult:
        buffer = io.StringIO()
        code = 0
        with contextlib.redirect_stdout(buffer), contextlib.redirect_stderr(buffer):
            try:
                main([str(arg) for arg in args])
            except SystemExit as exc:
                code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
        return CliResult(code, buffer.getvalue())

    return run
