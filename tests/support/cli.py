"""``flair-rec`` as the user runs it: in a child process, or in this one through ``main``."""

from __future__ import annotations

import contextlib
import io
import os
import random
import subprocess
import sys
import traceback
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from flair_rec.cli import main as _main_module
from flair_rec.cli.main import main


def cli(*args: str, cwd: Path | None = None, env: dict | None = None,
        timeout: float = 300) -> subprocess.CompletedProcess:
    """``flair-rec ARGS`` in a child process."""
    return subprocess.run([sys.executable, "-m", "flair_rec.cli.main", *map(str, args)],
                          capture_output=True, text=True, timeout=timeout, cwd=cwd,
                          env={**os.environ, "OMP_NUM_THREADS": "1", **(env or {})})


@dataclass
class Ran:
    """What ``run_cli`` did, shaped like ``subprocess.CompletedProcess``."""

    args: tuple[str, ...]
    returncode: int
    stdout: str
    stderr: str


def _exit_code(exc: SystemExit, stderr: io.StringIO) -> int:
    """The status the interpreter would exit with (a string code is printed to stderr)."""
    if exc.code is None:
        return 0
    if isinstance(exc.code, int):
        return exc.code
    print(exc.code, file=stderr)
    return 1


def _subprocess_warning_filters() -> None:
    """The filters of a fresh interpreter without -W / PYTHONWARNINGS (pytest's are others)."""
    warnings.resetwarnings()
    warnings.filterwarnings("default", category=DeprecationWarning, module="__main__",
                            append=True)
    for category in (DeprecationWarning, PendingDeprecationWarning, ImportWarning,
                     ResourceWarning):
        warnings.filterwarnings("ignore", category=category, append=True)


@contextlib.contextmanager
def _process_state_restored():
    """Put back the process-wide state a command may change: os.environ (``serve`` sets
    variables; ``main`` sets OPENBLAS_NUM_THREADS), torch's and faiss's thread counts and
    the global RNGs (``train`` / ``collect`` call ``configure_threads`` and
    ``seed_everything``; a resumed checkpoint sets the RNG states), sys.argv and the working
    folder. The CLI installs no signal handlers and no logging handlers."""
    import faiss

    torch = sys.modules.get("torch")
    environ = dict(os.environ)
    argv = sys.argv[:]
    cwd = os.getcwd()
    faiss_threads = faiss.omp_get_max_threads()
    torch_threads = torch.get_num_threads() if torch is not None else None
    python_rng, numpy_rng = random.getstate(), np.random.get_state()
    torch_rng = torch.get_rng_state() if torch is not None else None
    try:
        yield
    finally:
        os.environ.clear()
        os.environ.update(environ)
        sys.argv[:] = argv
        os.chdir(cwd)
        faiss.omp_set_num_threads(faiss_threads)
        random.setstate(python_rng)
        np.random.set_state(numpy_rng)
        torch = sys.modules.get("torch")
        if torch is not None:
            if torch_threads is not None:
                torch.set_num_threads(torch_threads)
                torch.set_rng_state(torch_rng)


def run_cli(*args) -> Ran:
    """``flair-rec ARGS`` in this process, as the console script runs it: exit code, and
    stdout and stderr captured apart (what ``cli`` returns, without the ~3-6 s start-up of a
    child importing torch).

    What the command prints through ``sys.stdout`` / ``sys.stderr`` is captured (typer.echo,
    progress lines, warnings as a fresh interpreter shows them, the traceback of an uncaught
    exception); what a C library writes to file descriptors 1 and 2 is not. Use ``cli`` for
    commands that are killed or signalled, run a server, read the child's environment, or
    need a fresh interpreter.
    """
    argv = [str(arg) for arg in args]
    out, err = io.StringIO(), io.StringIO()
    with _process_state_restored(), warnings.catch_warnings(record=True) as caught, \
            contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        _subprocess_warning_filters()
        sys.argv[:] = [_main_module.__file__, *argv]  # what the decision logs record
        try:
            main(argv)
            code = 0
        except SystemExit as exc:
            code = _exit_code(exc, err)
        except Exception:  # the interpreter would print the traceback and exit 1
            traceback.print_exc(file=err)
            code = 1
    for warning in caught:  # a fresh interpreter prints them to stderr
        err.write(warnings.formatwarning(warning.message, warning.category, warning.filename,
                                         warning.lineno, warning.line))
    return Ran(tuple(argv), code, out.getvalue(), err.getvalue())


def one_error_line(done: subprocess.CompletedProcess | Ran, *fragments: str) -> str:
    """The single ``error: ...`` line of a failed command (asserts the format): non-zero exit,
    exactly one non-empty line on stderr, starting with ``error: ``, no traceback. Takes the
    result of ``cli`` (a child) or of ``run_cli`` (this process)."""
    assert done.returncode != 0, done.stdout + done.stderr
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), done.stderr
    assert "Traceback" not in done.stderr
    for fragment in fragments:
        assert fragment in lines[0], (fragment, lines[0])
    return lines[0]


def run_main(*argv: str) -> tuple[int, str, str]:
    """:func:`run_cli` as ``(exit code, stdout, stderr)``."""
    ran = run_cli(*argv)
    return ran.returncode, ran.stdout, ran.stderr
