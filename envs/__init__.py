"""gymnasium environments of flair-rec (imported as ``flair_rec.envs``).

Importing this package registers every FlairRec id by *string* entry point, so
no env module (nor MuJoCo) is imported until an env is made:

| id | entry point | notes |
|---|---|---|
| ``FlairRec/RecSim-v0`` | ``recsim:RecSimEnv`` | 10 000 items, D = 30, 20 steps, native vector |
| ``FlairRec/RecSim-5k-v0`` | same | 5 000 items (Table 1's smaller item set) |
| ``FlairRec/RecSim-d60-v0`` | same | D = 60 |
| ``FlairRec/MineWorld-v0`` | ``mineworld:MineWorldEnv`` | 100 tools, 100 steps |
| ``FlairRec/MineWorld-small-v0`` | same | 10 tools |
| ``FlairRec/Reacher-v0`` | ``reacher:ComplexReacherEnv`` | D = 50 actions, 250 steps |
| ``FlairRec/Reacher-d5-v0`` | same | D = 5 (Table 1) |

``make_vector(env_id, num_envs, seed=...)`` returns the native vector env where
one is registered (``vector_entry_point``), else gymnasium's sync vector env.
"""

from __future__ import annotations

import importlib.util
from typing import Any

import gymnasium as gym
from gymnasium.envs.registration import register, registry

__all__ = ["ENV_IDS", "make_vector", "is_available", "entry_module"]

_RECSIM = "flair_rec.envs.recsim"
_MINEWORLD = "flair_rec.envs.mineworld"
_REACHER = "flair_rec.envs.reacher"

# id -> registration keywords (string entry points only: nothing is imported here)
_SPECS: dict[str, dict[str, Any]] = {
    "FlairRec/RecSim-v0": dict(entry_point=f"{_RECSIM}:RecSimEnv",
                               vector_entry_point=f"{_RECSIM}:RecSimVectorEnv",
                               max_episode_steps=20),
    "FlairRec/RecSim-5k-v0": dict(entry_point=f"{_RECSIM}:RecSimEnv",
                                  vector_entry_point=f"{_RECSIM}:RecSimVectorEnv",
                                  max_episode_steps=20, kwargs={"num_items": 5_000}),
    "FlairRec/RecSim-d60-v0": dict(entry_point=f"{_RECSIM}:RecSimEnv",
                                   vector_entry_point=f"{_RECSIM}:RecSimVectorEnv",
                                   max_episode_steps=20, kwargs={"dim": 60}),
    "FlairRec/MineWorld-v0": dict(entry_point=f"{_MINEWORLD}:MineWorldEnv",
                                  max_episode_steps=100),
    "FlairRec/MineWorld-small-v0": dict(entry_point=f"{_MINEWORLD}:MineWorldEnv",
                                        max_episode_steps=100, kwargs={"num_tools": 10}),
    "FlairRec/Reacher-v0": dict(entry_point=f"{_REACHER}:ComplexReacherEnv",
                                max_episode_steps=250, kwargs={"action_dim": 50}),
    "FlairRec/Reacher-d5-v0": dict(entry_point=f"{_REACHER}:ComplexReacherEnv",
                                   max_episode_steps=250, kwargs={"action_dim": 5}),
}

ENV_IDS: tuple[str, ...] = tuple(_SPECS)

for _env_id, _spec in _SPECS.items():
    if _env_id not in registry:  # re-import safe
        register(id=_env_id, **_spec)


def entry_module(env_id: str) -> str:
    """The module that implements ``env_id`` (from its registered entry point)."""
    entry_point = gym.spec(env_id).entry_point
    if not isinstance(entry_point, str):
        return getattr(entry_point, "__module__", "")
    return entry_point.split(":", 1)[0]


def is_available(env_id: str) -> bool:
    """Whether the module implementing ``env_id`` is installed (without importing it)."""
    try:
        return importlib.util.find_spec(entry_module(env_id)) is not None
    except ModuleNotFoundError:
        return False


def make_vector(env_id: str, num_envs: int, *, seed: int | None = None,
                **kwargs: Any) -> gym.vector.VectorEnv:
    """A ``VectorEnv`` of ``num_envs`` copies of ``env_id``; ``kwargs`` go to the env.

    Native (``vector_entry_point``) where registered, else ``SyncVectorEnv``;
    both autoreset in next-step mode. With ``seed`` the envs are reset with it
    (sub-env i gets ``seed + i``) and the action space is seeded, so the
    caller's following ``reset()`` (no seed) continues deterministically.
    """
    spec = gym.spec(env_id)
    mode = "vector_entry_point" if spec.vector_entry_point is not None else "sync"
    envs = gym.make_vec(env_id, num_envs=num_envs, vectorization_mode=mode, **kwargs)
    if seed is not None:
        envs.reset(seed=seed)
        envs.action_space.seed(seed)
    return envs
