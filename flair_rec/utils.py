"""Shared helpers: atomic file writes, hashing, seeding, polyak averaging, schedules,
and loading the benchmark scripts behind ``flair-rec bench``.

Each lives here once; agents, training, export and serving call these rather
than re-implementing them.
"""

from __future__ import annotations

import contextlib
import datetime
import errno
import hashlib
import importlib.util
import json
import os
import random
import re
import shutil
import sys
import tempfile
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` on success.

    A crash mid-write leaves the old file (or nothing) -- never a torn file. The file
    ends with the mode a plain ``open()`` would give it (``0o666`` less the umask), not
    ``mkstemp``'s 0600. Errors name ``path`` (not the temporary file), with the errno
    name, e.g. ``OSError: items.parquet: No space left on device (ENOSPC)``.
    """
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(errno.EISDIR, "is a directory; give the path of a file to "
                                "write", str(path))
    # On failure, name the file the caller asked for, not the temporary one.
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OSError(exc.errno, f"cannot create its folder {path.parent} ({exc.strerror})",
                      str(path)) from None
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise OSError(exc.errno, f"cannot write there ({exc.strerror})", str(path)) from None
    tmp_path = Path(tmp)
    try:
        os.fchmod(fd, 0o666 & ~current_umask())
        os.close(fd)
        with write_errors_named(lambda exc: write_error(exc, path, tmp_path)):
            yield tmp_path
            replace_synced(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def current_umask() -> int:
    """The process umask (read without changing it where /proc allows)."""
    try:
        with open("/proc/self/status", encoding="ascii") as status:
            for line in status:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    with _UMASK_LOCK:  # os.umask can only be read by setting it
        mask = os.umask(0o022)
        os.umask(mask)
    return mask


_UMASK_LOCK = threading.Lock()
_LOW_SPACE = 1 << 20  # bytes: a failed write with less free space than this was ENOSPC


@contextlib.contextmanager
def write_errors_named(name: Callable[[BaseException], OSError | None]) -> Iterator[None]:
    """A write error of the block (an OSError, or the RuntimeError torch or faiss raise) raised
    as the OSError ``name`` makes of it, naming the file the user asked for; an error ``name``
    gives None for, as it was."""
    try:
        yield
    except (OSError, RuntimeError) as exc:
        named = name(exc)
        if named is None:
            raise
        raise named from None


def write_error(exc: BaseException, path: str | os.PathLike,
                tmp_path: str | os.PathLike | None = None) -> OSError | None:
    """``exc`` of a write to ``path`` (or its temporary ``tmp_path``) as an OSError naming
    ``path`` and the errno name, e.g. ``No space left on device (ENOSPC)``; None when
    ``exc`` is about another file or not about writing (leave it as it is)."""
    path = Path(path)
    filename = getattr(exc, "filename", None)
    if filename is not None and Path(filename) not in (path, Path(tmp_path or path)):
        return None
    code = getattr(exc, "errno", None)
    if code is None:
        found = re.search(r"\[errno (\d+)\]", str(exc), flags=re.IGNORECASE)
        code = int(found.group(1)) if found else None
    limit = _file_size_limit()
    if code is None:
        # numpy, torch and faiss report a short write without its errno: a full disk shows
        # as (almost) no free space left where the file was being written, the file size
        # limit (ulimit -f) as a file that reached it
        try:
            if shutil.disk_usage(path.parent).free < _LOW_SPACE:
                code = errno.ENOSPC
            elif limit is not None and os.path.getsize(tmp_path or path) + _LOW_SPACE > limit:
                code = errno.EFBIG
        except OSError:
            pass
    if code is None:
        if isinstance(exc, OSError):
            return OSError(None, f"cannot be written ({exc})".splitlines()[0], str(path))
        return None
    reason = f"{os.strerror(code)} ({errno.errorcode.get(code, code)})"
    if code == errno.EFBIG and limit is not None:
        reason += f"; the file size limit of this process (ulimit -f) is {limit} bytes"
    return OSError(code, reason, str(path))


def _file_size_limit() -> int | None:
    """The process's file size limit in bytes (``ulimit -f``; None when unlimited)."""
    try:
        import resource
    except ImportError:  # pragma: no cover - not on Windows
        return None
    soft, _ = resource.getrlimit(resource.RLIMIT_FSIZE)
    return None if soft == resource.RLIM_INFINITY else int(soft)


def replace_synced(tmp_path: str | os.PathLike, path: str | os.PathLike) -> None:
    """fsync the finished ``tmp_path`` and rename it onto ``path`` (the commit of a write).

    For files written incrementally under a temporary name (e.g. a Parquet part) that
    cannot use :func:`atomic_path`'s ``with`` block.
    """
    with open(tmp_path, "rb+") as handle:
        os.fsync(handle.fileno())
    os.replace(tmp_path, path)


def exchange_paths(a: str | os.PathLike, b: str | os.PathLike) -> bool:
    """Swap the names of ``a`` and ``b`` (both must exist) in one atomic step: Linux's
    ``renameat2(RENAME_EXCHANGE)``. False, with nothing changed, where the system or the file
    system cannot (then the caller falls back to two renames)."""
    rename = _renameat2()
    if rename is None:
        return False
    import ctypes

    if rename(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    code = ctypes.get_errno()
    if code in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EXDEV):
        return False
    raise OSError(code, os.strerror(code), os.fspath(b))


_AT_FDCWD = -100
_RENAME_EXCHANGE = 2


def _renameat2():
    """glibc's ``renameat2`` (None elsewhere)."""
    global _RENAMEAT2
    if _RENAMEAT2 is None:
        _RENAMEAT2 = False
        if sys.platform.startswith("linux"):
            import ctypes

            try:
                libc = ctypes.CDLL(None, use_errno=True)
                function = libc.renameat2
            except (OSError, AttributeError):
                pass
            else:
                function.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int,
                                     ctypes.c_char_p, ctypes.c_uint]
                function.restype = ctypes.c_int
                _RENAMEAT2 = function
    return _RENAMEAT2 or None


_RENAMEAT2 = None


def process_alive(pid: int) -> bool:
    """Whether process ``pid`` exists on this machine (another user's counts)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # EPERM: it exists, another user's
        return True
    return True


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_path`)."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write UTF-8 ``text`` to ``path`` atomically."""
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | os.PathLike, obj: Any) -> None:
    """Write ``obj`` as indented, key-sorted JSON atomically (numpy scalars/arrays, Paths ok).

    The file is always valid JSON: NaN and infinities, which JSON has no words for, are
    written as null.
    """
    text = json.dumps(_finite(obj), indent=2, sort_keys=True, default=_json_default,
                      allow_nan=False)
    atomic_write_text(path, text + "\n")


def _finite(obj: Any) -> Any:
    """``obj`` with non-finite floats (also numpy's, in arrays too) replaced by None."""
    if isinstance(obj, float | np.floating):
        return float(obj) if np.isfinite(obj) else None
    if isinstance(obj, np.ndarray):
        return _finite(obj.tolist())
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, dict):
        return {key: _finite(value) for key, value in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(value) for value in obj]
    return obj


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, datetime.date | datetime.time):  # TOML dates and times
        return obj.isoformat()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def sha256_file(path: str | os.PathLike, chunk_size: int = 1 << 20) -> str:
    """Hex SHA-256 of a file's bytes, read in chunks."""
    return sha256_files(path, chunk_size=chunk_size)


def sha256_files(*paths: str | os.PathLike, chunk_size: int = 1 << 20) -> str:
    """Hex SHA-256 of the files' bytes one after the other (as if concatenated)."""
    digest = hashlib.sha256()
    for path in paths:
        with open(path, "rb") as handle:
            while chunk := handle.read(chunk_size):
                digest.update(chunk)
    return digest.hexdigest()


def sha256_arrays(*arrays: np.ndarray) -> str:
    """Content hash of numpy arrays (dtype, shape and bytes)."""
    digest = hashlib.sha256()
    for array in arrays:
        array = np.ascontiguousarray(array)
        digest.update(str(array.dtype).encode())
        digest.update(str(array.shape).encode())
        digest.update(array.tobytes())
    return digest.hexdigest()


def seed_everything(seed: int) -> None:
    """Seed python, numpy's legacy global RNG and torch (if already imported)."""
    random.seed(seed)
    np.random.seed(seed % (2**32))
    import sys

    if "torch" in sys.modules:
        import torch

        torch.manual_seed(seed)


#: The packages whose versions can move a seeded result; recorded in every run's summary.
RESULT_PACKAGES = ("flair-rec", "torch", "numpy", "faiss-cpu", "gymnasium", "mujoco",
                   "pyarrow", "onnxruntime")


def package_versions(names: tuple[str, ...] = RESULT_PACKAGES) -> dict[str, str | None]:
    """Installed version of each distribution in ``names`` (``None`` where not installed),
    with the Python version under ``"python"``: the provenance a seeded result needs."""
    import importlib.metadata
    import platform

    versions: dict[str, str | None] = {"python": platform.python_version()}
    for name in names:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = None
    return versions


def polyak_update(params, target_params, tau: float) -> None:
    """``target <- tau * online + (1 - tau) * target``, in place, without grad.

    ``params`` / ``target_params`` are iterables of torch tensors (e.g.
    ``module.parameters()``) in matching order.
    """
    import torch

    params, target_params = list(params), list(target_params)
    if len(params) != len(target_params):
        raise ValueError(f"polyak_update: {len(params)} parameters, {len(target_params)} "
                         "targets")
    with torch.no_grad():  # the per-tensor mul_ / add_, as two calls over every tensor
        torch._foreach_mul_(target_params, 1.0 - tau)
        torch._foreach_add_(target_params, params, alpha=tau)


def linear_schedule(start: float, end: float, duration: int, step: int) -> float:
    """Linear decay from ``start`` to ``end`` over ``duration`` steps, then flat."""
    if duration <= 0:
        return end
    fraction = min(max(step, 0) / duration, 1.0)
    return start + fraction * (end - start)


BENCHMARKS_DIR = Path(__file__).resolve().parents[1] / "benchmarks"


def load_benchmark(name: str) -> ModuleType:
    """Import ``benchmarks/<name>.py`` of the source checkout (the harness of ``flair-rec bench``).

    The benchmark scripts are not part of the installed package; outside a source
    checkout this raises :class:`~flair_rec.errors.UsageError`.
    """
    from flair_rec.errors import UsageError

    path = BENCHMARKS_DIR / f"{name}.py"
    if not path.is_file():
        raise UsageError(f"{path}: benchmark script not found (benchmarks run from a source "
                         f"checkout)")
    spec = importlib.util.spec_from_file_location(f"flair_rec_{name}", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def env_float(name: str, default: float) -> float:
    """The environment variable ``name`` as a float; ``default`` when unset or not a number."""
    try:
        return float(os.environ.get(name, default))
    except ValueError:
        return default
