"""Checkpoint files that load without pickle: ``torch.load(path, weights_only=True)``.

A checkpoint holds tensors, numbers, strings, bytes, None, lists, tuples and dicts
only, so reading one cannot run code (``weights_only=True`` refuses any other
object). Numpy arrays, which torch's safe loader does not accept, are stored as
``{"__ndarray__": tensor-or-bytes, "dtype": str, "shape": [...]}`` and turned back
into arrays by :func:`read_checkpoint`; numpy scalars become Python numbers.

The training vector env is checkpointed the same way (:func:`env_state`): an env
exposes its mutable state as arrays and generator states through
``state_dict()`` / ``load_state_dict()`` (RecSim's native vector env does, and
so do MineWorld and Reacher, which are stepped by gymnasium's ``SyncVectorEnv``:
its autoreset flags, each sub-env's wrapper counters and ``np_random`` state are
saved next to the env's own ``state_dict``). A resumed run rebuilds its envs from
the run's config and loads that state into them.
"""

from __future__ import annotations

import os
import random
import re
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from flair_rec.errors import CheckpointError
from flair_rec.utils import atomic_path

_ARRAY_TAG = "__ndarray__"
# dtypes torch can hold as a tensor (zero-copy both ways); others go as raw bytes
_TENSOR_DTYPES = {np.dtype(name) for name in (
    "bool", "uint8", "int8", "int16", "int32", "int64", "uint16", "uint32", "uint64",
    "float16", "float32", "float64", "complex64", "complex128")}


def encode(obj: Any) -> Any:
    """``obj`` with numpy arrays / scalars replaced by what ``weights_only`` loads."""
    if isinstance(obj, np.ndarray):
        if obj.dtype.hasobject:
            raise TypeError(f"checkpoint: object arrays cannot be saved ({obj.dtype})")
        array = np.ascontiguousarray(obj)
        data: Any = (torch.from_numpy(array.copy()) if array.dtype in _TENSOR_DTYPES
                     else array.tobytes())
        return {_ARRAY_TAG: data, "dtype": array.dtype.str, "shape": list(array.shape)}
    if isinstance(obj, np.generic):
        return obj.item()
    return _map_inside(obj, encode)


def decode(obj: Any) -> Any:
    """Inverse of :func:`encode`."""
    if isinstance(obj, dict) and _ARRAY_TAG in obj:
        return _array(obj)
    return _map_inside(obj, decode)


def _map_inside(obj: Any, function: Callable[[Any], Any]) -> Any:
    """A dict, list or tuple rebuilt of ``function`` of each of its values (a dict keeps its
    type and keys); any other object as it is."""
    if isinstance(obj, dict):
        return type(obj)((key, function(value)) for key, value in obj.items())
    if isinstance(obj, list):
        return [function(value) for value in obj]
    if isinstance(obj, tuple):
        return tuple(function(value) for value in obj)
    return obj


def _array(entry: dict) -> np.ndarray:
    dtype = np.dtype(str(entry["dtype"]))
    if dtype.hasobject:
        raise ValueError(f"object dtype {dtype}")
    shape = tuple(int(n) for n in entry["shape"])
    data = entry[_ARRAY_TAG]
    if isinstance(data, torch.Tensor):
        array = data.numpy()
    else:
        array = np.frombuffer(bytes(data), dtype=dtype)
    return array.astype(dtype, copy=False).reshape(shape)


def save_checkpoint(path: str | os.PathLike, state: dict[str, Any]) -> None:
    """``torch.save`` the encoded ``state`` to ``path`` (callers make it atomic)."""
    with open(path, "wb") as handle:
        torch.save(encode(state), handle)
        handle.flush()


def keep_copy(path: str | os.PathLike, copy: str | os.PathLike) -> None:
    """Make ``copy`` hold the checkpoint ``path`` now holds: a hard link (no bytes written;
    ``path`` is only ever replaced by a rename, so the link keeps this version), else a
    copy; either way under a temporary name renamed onto ``copy``."""
    with atomic_path(copy) as tmp:
        tmp.unlink()
        try:
            os.link(path, tmp)
        except OSError:  # a file system without hard links
            shutil.copyfile(path, tmp)


def read_checkpoint(path: str | os.PathLike, *, required: tuple[str, ...] = (),
                    format_version: int | None = None) -> dict[str, Any]:
    """Load a checkpoint with ``weights_only=True``; CheckpointError in one line if it
    cannot be read, holds anything else than plain data, has another ``format`` or lacks
    one of the ``required`` entries."""
    path = Path(path)
    try:
        raw = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise CheckpointError(f"{path}: file not found") from None
    except Exception as exc:  # noqa: BLE001 - torch raises many types for bad files
        found = re.search(r"GLOBAL ([\w.]+)", str(exc))
        if type(exc).__name__ == "UnpicklingError" and found:
            raise CheckpointError(
                f"{path}: refused: it references {found.group(1)}, not only tensors, numbers, "
                f"strings, lists and dicts (loading it would need pickle, which can run "
                f"code); re-create it with this flair-rec") from None
        if type(exc).__name__ == "UnpicklingError":
            raise CheckpointError(f"{path}: cannot read checkpoint (not a torch checkpoint "
                                  "file)") from None
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        raise CheckpointError(f"{path}: cannot read checkpoint ({type(exc).__name__}"
                              f"{': ' + reason[:160] if reason else ''})") from None
    if not isinstance(raw, dict):
        raise CheckpointError(f"{path}: not a flair-rec checkpoint (a {type(raw).__name__}, "
                              "expected a dict)")
    if format_version is not None and raw.get("format") != format_version:
        raise CheckpointError(f"{path}: checkpoint format {raw.get('format')!r}, this "
                              f"flair-rec reads format {format_version}; train the run again")
    missing = [key for key in required if key not in raw]
    if missing:
        raise CheckpointError(f"{path}: checkpoint has no entry {missing[0]!r}; it is "
                              "incomplete or not a flair-rec checkpoint")
    try:
        return decode(raw)
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{path}: malformed array entry in the checkpoint "
                              f"({type(exc).__name__}: {exc})".splitlines()[0]) from None


# ----------------------------------------------------------------------------- RNGs

def global_rng_states() -> dict[str, Any]:
    """Python's and numpy's global RNG states and torch's CPU generator, as plain data."""
    version, internal, gauss = random.getstate()
    legacy = np.random.get_state(legacy=False)
    return {"python": {"version": version, "internal": list(internal), "gauss": gauss},
            "numpy": {"key": legacy["state"]["key"], "pos": int(legacy["state"]["pos"]),
                      "has_gauss": int(legacy["has_gauss"]),
                      "gauss": float(legacy["gauss"])},
            "torch": torch.get_rng_state()}


def set_global_rng_states(states: dict[str, Any]) -> None:
    """Restore :func:`global_rng_states`."""
    py = states["python"]
    random.setstate((int(py["version"]), tuple(int(v) for v in py["internal"]), py["gauss"]))
    legacy = states["numpy"]
    np.random.set_state(("MT19937", np.asarray(legacy["key"], dtype=np.uint32),
                         int(legacy["pos"]), int(legacy["has_gauss"]), float(legacy["gauss"])))
    torch.set_rng_state(states["torch"])


# ----------------------------------------------------------------------------- envs

def env_state(env: Any) -> dict[str, Any] | None:
    """The vector env's state as plain data, or None where an env does not expose it."""
    if callable(getattr(env, "state_dict", None)):
        return {"kind": "native", "state": env.state_dict()}
    sub_envs = getattr(env, "envs", None)
    autoreset = getattr(env, "_autoreset_envs", None)
    if sub_envs is None or autoreset is None:
        return None
    states = [_single_env_state(sub) for sub in sub_envs]
    if any(state is None for state in states):
        return None
    return {"kind": "sync", "autoreset": np.asarray(autoreset).copy(), "envs": states}


def load_env_state(env: Any, state: dict[str, Any]) -> None:
    """Load :func:`env_state` into ``env``, built from the same config."""
    if state["kind"] == "native":
        env.load_state_dict(state["state"])
        return
    sub_envs = list(env.envs)
    if state["kind"] != "sync" or len(state["envs"]) != len(sub_envs):
        raise CheckpointError(f"env state of kind {state['kind']!r} with "
                              f"{len(state.get('envs', []))} sub-envs does not fit this "
                              f"{type(env).__name__} of {len(sub_envs)}")
    env._autoreset_envs[...] = np.asarray(state["autoreset"], dtype=bool)
    for sub, sub_state in zip(sub_envs, state["envs"], strict=True):
        _load_single_env_state(sub, sub_state)


def _wrapper_chain(env: Any) -> list[Any]:
    chain = [env]
    while hasattr(chain[-1], "env") and chain[-1] is not chain[-1].unwrapped:
        chain.append(chain[-1].env)
    return chain


def _single_env_state(env: Any) -> dict[str, Any] | None:
    base = env.unwrapped
    if not callable(getattr(base, "state_dict", None)):
        return None
    # Wrappers (TimeLimit, OrderEnforcing, the env checker) keep plain counters and flags.
    wrappers = [{key: value for key, value in vars(wrapper).items()
                 if isinstance(value, bool | int | float) or value is None}
                for wrapper in _wrapper_chain(env)[:-1]]
    rng = base._np_random
    return {"wrappers": wrappers, "env": base.state_dict(),
            "np_random": None if rng is None else rng.bit_generator.state,
            "np_random_seed": base._np_random_seed}


def _load_single_env_state(env: Any, state: dict[str, Any]) -> None:
    chain = _wrapper_chain(env)
    if len(state["wrappers"]) != len(chain) - 1:
        raise CheckpointError("env state: the wrappers of the saved env differ from this one")
    for wrapper, values in zip(chain[:-1], state["wrappers"], strict=True):
        for key, value in values.items():
            if key in vars(wrapper):
                setattr(wrapper, key, value)
    base = env.unwrapped
    if state["np_random"] is not None:
        # in place: the env may share its generator (Reacher's inner MuJoCo env does)
        base.np_random.bit_generator.state = state["np_random"]
    base._np_random_seed = state["np_random_seed"]
    base.load_state_dict(state["env"])
