"""What an env knows beyond the gymnasium API, declared by the env class itself.

The training loop measures a run against the env's *reference* and, at evaluations, takes
its retrieval apart with the env's item values. An env offers these by deriving from
``EnvCapabilities`` and overriding what it knows; the defaults know nothing, so an env
without them (Reacher) needs no code and no caller branches on an env's id:

* ``reference()``: a ``Reference`` -- a policy (RecSim's best item: ``policy(obs) -> (B, m)``
  actions) or a planned return per episode (MineWorld's optimal planner:
  ``episode_return(seed)``), with its name for the run's summary; None without one;
* ``item_values()``: ``states (B, S) -> (B, N)`` the expected reward of every item (RecSim),
  for the retrieval diagnostics; None without.

``capabilities(env)`` finds the declaring env of a single env, a native vector env or
gymnasium's sync vector env (its first sub-env).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Reference:
    """A run's yardstick: the return it is measured against (docs/training.md)."""

    name: str
    """``"best-item"``, ``"planner"``: the summary's ``reference``."""
    policy: Callable[[np.ndarray], np.ndarray] | None = None
    """obs ``(B, ...)`` -> actions ``(B, m)``; rolled out like the agent."""
    episode_return: Callable[[int], float] | None = None
    """seed -> the return of one episode from ``reset(seed=seed)``, planned."""


class EnvCapabilities:
    """Mixin of an env class: what it knows beyond gymnasium. The defaults know nothing."""

    def reference(self) -> Reference | None:
        """The run's reference, or None."""
        return None

    def item_values(self) -> Callable[[np.ndarray], np.ndarray] | None:
        """``states (B, S) -> (B, N)`` expected reward of every item, or None."""
        return None


_NOTHING = EnvCapabilities()


def capabilities(env: Any) -> EnvCapabilities:
    """The declaring env behind ``env`` (itself, its unwrapped env or its first sub-env);
    an env that declares nothing answers with the defaults."""
    candidates = [env, getattr(env, "unwrapped", None)]
    sub_envs = getattr(env, "envs", None)
    if sub_envs:
        candidates.append(getattr(sub_envs[0], "unwrapped", sub_envs[0]))
    for candidate in candidates:
        if isinstance(candidate, EnvCapabilities):
            return candidate
    return _NOTHING


__all__ = ["EnvCapabilities", "Reference", "capabilities"]
