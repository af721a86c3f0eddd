"""Replacing a folder (a model bundle, a faiss index folder) so that a kill at any instant
leaves the old version or the new one whole at its path, and two writers never interleave.

A writer of ``TARGET``

1. takes the lock of ``TARGET`` (:func:`writer_lock`: ``flock`` on ``.TARGET.lock`` beside
   it), so a second writer waits for the first to finish and then reads what it wrote;
2. puts back what a killed writer left (:func:`recover`, done by :func:`writer_lock`);
3. writes the new version into a temporary folder beside it (:func:`new_version`,
   ``.TARGET.pid<PID>-*.tmp``);
4. publishes it (:func:`publish`, at the end of :func:`new_version`'s block): with
   ``renameat2(RENAME_EXCHANGE)`` (Linux: ext4, xfs, btrfs, tmpfs) the two folders trade
   names in one atomic step, so ``TARGET`` is always a whole version; the previous one, now
   at the temporary name, is deleted after. Where the file system cannot exchange,
   ``TARGET`` is renamed to ``.TARGET.old-<PID>`` and the new folder onto ``TARGET``: a kill
   between the two renames leaves no ``TARGET`` but the previous version whole at
   ``.TARGET.old-<PID>``, which the next writer's :func:`recover` renames back.

:func:`recover` never deletes the only copy of a version: a ``.TARGET.old-<PID>`` of a
process that is gone is renamed back onto a missing ``TARGET``, and deleted only when
``TARGET`` is there (the swap it belonged to finished). Temporary folders of gone
processes hold either an unpublished new version or an already replaced old one; they
are deleted. Folders of live processes are left alone.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import re
import shutil
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

from flair_rec.utils import (
    current_umask,
    exchange_paths,
    process_alive,
    write_error,
    write_errors_named,
)


def lock_path(target: Path) -> Path:
    """``.TARGET.lock`` beside ``target``: the file :func:`writer_lock` locks."""
    return target.parent / f".{target.name}.lock"


@contextlib.contextmanager
def writer_lock(target: str | os.PathLike, *, what: str = "folder") -> Iterator[None]:
    """Hold the exclusive lock of ``target`` (waiting for another writer, with one line on
    stderr naming its process id) until the block ends, and first :func:`recover` what a
    killed writer left. The lock goes with the process, so a killed writer never leaves it
    held."""
    target = Path(target)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(lock_path(target), os.O_RDWR | os.O_CREAT, 0o666)
    except OSError as exc:
        raise OSError(exc.errno, f"cannot create the lock of {what} {target} "
                                 f"({exc.strerror})", str(lock_path(target))) from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode("ascii", "replace").strip() or "?"
            print(f"{target}: waiting for process {holder}, another writer of this {what}, "
                  f"to finish", file=sys.stderr, flush=True)
            fcntl.flock(fd, fcntl.LOCK_EX)
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        recover(target)
        yield
    finally:
        os.close(fd)  # releases the lock


def temp_folder(target: Path) -> Path:
    """A new ``.TARGET.pid<PID>-*.tmp`` folder beside ``target`` (with the mode the umask
    gives) to write the new version into."""
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.pid{os.getpid()}-", suffix=".tmp",
                                dir=target.parent))
    os.chmod(tmp, 0o777 & ~current_umask())  # mkdtemp makes it 0700
    return tmp


def write_error_in(exc: BaseException, tmp: Path, target: Path) -> OSError | None:
    """``exc`` of a write into the temporary folder ``tmp`` as an OSError naming the file of
    ``target`` it was for and the errno (``No space left on device (ENOSPC)``, also where
    torch, numpy or faiss report only a short write); None when it is no write error."""
    filename = getattr(exc, "filename", None)
    inner = Path(filename) if isinstance(filename, str | os.PathLike) else tmp
    named = write_error(exc, inner, inner)
    if named is None:
        return None
    where = target / inner.relative_to(tmp) if tmp in inner.parents else target
    return OSError(named.errno, named.strerror, str(where))


@contextlib.contextmanager
def new_version(target: Path) -> Iterator[Path]:
    """Steps 3 and 4 (holding :func:`writer_lock`): yield a :func:`temp_folder` to write the new
    version into; :func:`publish` it when the block ends without an exception. A write that
    failed (a full disk) is raised naming ``target``'s file; the temporary folder never
    stays behind."""
    tmp = temp_folder(target)
    try:
        with write_errors_named(lambda exc: write_error_in(exc, tmp, target)):
            yield tmp
            publish(tmp, target)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def publish(tmp: Path, target: Path) -> None:
    """Put the finished folder ``tmp`` at ``target`` (module docstring: how); the previous
    version is deleted once ``target`` holds the new one. An empty folder at ``target``
    just makes way."""
    if target.is_dir() and not target.is_symlink() and not any(target.iterdir()):
        target.rmdir()
    if not target.exists():
        os.replace(tmp, target)
        return
    if exchange_paths(tmp, target):
        shutil.rmtree(tmp, ignore_errors=True)  # now the previous version
        return
    old = target.with_name(f".{target.name}.old-{os.getpid()}")
    os.replace(target, old)
    os.replace(tmp, target)
    shutil.rmtree(old, ignore_errors=True)


def recover(target: Path) -> list[str]:
    """Clean up after writers of ``target`` that were killed (module docstring: the rules);
    returns one line per folder put back (also printed on stderr) or deleted. Call it
    holding the lock (:func:`writer_lock` does)."""
    pattern = re.compile(rf"^\.{re.escape(target.name)}\.(?:pid(\d+)-.*\.tmp|old-(\d+)|"
                         rf"[^.]+\.tmp)$")
    if not target.parent.is_dir():
        return []
    done: list[str] = []
    leftovers = []
    for entry in target.parent.iterdir():
        found = pattern.match(entry.name)
        if not found or not entry.is_dir() or entry.is_symlink():
            continue
        pid = found.group(1) or found.group(2)
        if pid is not None and int(pid) != os.getpid() and process_alive(int(pid)):
            continue
        leftovers.append((found.group(2) is not None, entry))
    # a previous version first, the newest if several writers were killed in a row
    olds = sorted((entry for is_old, entry in leftovers if is_old),
                  key=lambda entry: entry.stat().st_mtime, reverse=True)
    for entry in olds:
        if not target.exists() and not target.is_symlink():
            os.replace(entry, target)
            line = (f"{target}: put back the previous version that a killed writer left at "
                    f"{entry.name}")
            print(line, file=sys.stderr, flush=True)
            done.append(line)
        else:
            shutil.rmtree(entry, ignore_errors=True)
            done.append(f"{target}: deleted {entry.name}, replaced by the version at {target}")
    for is_old, entry in leftovers:
        if not is_old:
            shutil.rmtree(entry, ignore_errors=True)
            done.append(f"{target}: deleted {entry.name}, a killed writer's temporary folder")
    return done

