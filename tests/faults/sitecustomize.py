"""Fault injection for ``tests/test_crash_safety.py`` (and ``scripts/hostile.py``).

Put this folder first on ``PYTHONPATH`` and set ``FLAIR_REC_KILL_AT=N``: the process is
killed with SIGKILL (no ``finally``, no cleanup: what ``kill -9`` does) just after its N-th
*commit*, a call of ``os.rename``, ``os.replace``, ``os.fsync`` or
``flair_rec.utils.exchange_paths`` (the swap of two folders). Iterating N = 1, 2, ...
until the command exits on its own kills it once after each of its writes, the last
included. ``FLAIR_REC_FAULT_TRACE=FILE`` appends
one line per commit (its number, the call and its first path) to FILE.
``FLAIR_REC_NO_EXCHANGE=1`` makes ``exchange_paths`` answer "not supported", as on a file
system without ``renameat2(RENAME_EXCHANGE)``, to test the two-rename fallback.
"""

import os
import signal

_KILL_AT = int(os.environ.get("FLAIR_REC_KILL_AT", "0") or 0)
_TRACE = os.environ.get("FLAIR_REC_FAULT_TRACE")
_NO_EXCHANGE = os.environ.get("FLAIR_REC_NO_EXCHANGE") == "1"
_count = 0


def _commit(name, path):
    global _count
    _count += 1
    if _TRACE:
        where = path if isinstance(path, int) else os.fspath(path)
        with open(_TRACE, "a", encoding="utf-8") as trace:
            trace.write(f"{_count} {name} {where}\n")
    if _count == _KILL_AT:
        os.kill(os.getpid(), signal.SIGKILL)


def _wrap(name, function):
    def wrapped(first, *args, **kwargs):
        result = function(first, *args, **kwargs)
        _commit(name, first)
        return result

    wrapped.__wrapped__ = function
    return wrapped


if _KILL_AT or _TRACE or _NO_EXCHANGE:
    for _name in ("rename", "replace", "fsync"):
        setattr(os, _name, _wrap(_name, getattr(os, _name)))
    import flair_rec.utils as _utils

    if _NO_EXCHANGE:
        _utils.exchange_paths = lambda a, b: False
    else:
        _utils.exchange_paths = _wrap("exchange", _utils.exchange_paths)
