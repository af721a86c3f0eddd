"""Vector envs for training and evaluation, stepping them, and rolling a policy out
for a mean return (random, reference and evaluation returns). Torch-free: ``flair-rec
collect`` steps its envs with ``rollout``."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from flair_rec.config import TrainConfig
from flair_rec.envs import make_vector  # also registers the env ids
from flair_rec.errors import ConfigError


def make_envs(config: TrainConfig, num_envs: int, seed: int, catalog: Any = None) -> Any:
    """The vector env of ``config`` (native where the env has one)."""
    kwargs = dict(config.env_kwargs)
    if catalog is not None:
        kwargs["catalog"] = catalog
    try:
        return make_vector(config.env_id, num_envs, seed=seed, **kwargs)
    except TypeError as exc:  # an unknown keyword of the env
        raise ConfigError(f"env {config.env_id}: {exc}") from None


def _autoreset_mode(env: Any) -> str:
    mode = env.metadata.get("autoreset_mode", "NextStep")
    return str(getattr(mode, "value", mode))


def _to_env_actions(env: Any, actions: np.ndarray) -> np.ndarray:
    """Agent actions (B, m) positions -> what the vector env's action space takes."""
    space = env.single_action_space
    if isinstance(space, gym.spaces.Discrete):
        return actions[:, 0]
    return actions


class Stepper:
    """Steps a vector env and resets finished sub-envs at once, under any autoreset mode.

    ``step`` returns ``next_obs`` for the agent to act on next (reset observations
    where an episode ended) and the *true* next observation of each transition
    (the final one where an episode ended). In gymnasium's NEXT_STEP (and DISABLED)
    mode finished sub-envs are reset right away with ``reset(options={"reset_mask"})``
    so no env step is spent on an auto-reset; in SAME_STEP mode the final
    observations come from ``info["final_obs"]``.

    ``spend_autoreset=True`` (NEXT_STEP mode only; ``spends_autoreset`` says whether it
    applies) leaves finished sub-envs to the env's own auto-reset at their next step:
    ``next_obs`` is then their final observation and that next step's action is ignored.
    """

    def __init__(self, env: Any, *, spend_autoreset: bool = False) -> None:
        self.env = env
        self.mode = _autoreset_mode(env)
        self.spends_autoreset = bool(spend_autoreset) and self.mode == "NextStep"

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, ...]:
        env = self.env
        next_obs, rewards, terminated, truncated, info = env.step(_to_env_actions(env, actions))
        next_obs = np.asarray(next_obs)
        rewards = np.asarray(rewards, dtype=np.float64)
        terminated = np.asarray(terminated, dtype=bool)
        truncated = np.asarray(truncated, dtype=bool)
        done = terminated | truncated
        final_obs = next_obs
        if done.any() and not self.spends_autoreset:
            final_obs = next_obs.copy()
            if self.mode == "SameStep":
                finals = info.get("final_obs", info.get("final_observation"))
                for i in np.flatnonzero(done):
                    final_obs[i] = finals[i]
            else:
                reset_obs, _ = env.reset(options={"reset_mask": done})
                next_obs = np.where(done.reshape(-1, *[1] * (next_obs.ndim - 1)),
                                    np.asarray(reset_obs), next_obs)
        return next_obs, final_obs, rewards, terminated, truncated, info


def step_clicks(info: dict, batch: int, slate_size: int) -> np.ndarray | None:
    clicks = info.get("clicks")
    if clicks is None:
        return None
    return np.asarray(clicks, dtype=np.int8).reshape(batch, slate_size)


@dataclass
class RolloutStep:
    """One vector step of :func:`rollout`, as ``on_step`` sees it."""

    obs: np.ndarray
    """``(n, ...)`` the observations acted on."""
    output: Any
    """What the policy returned for ``obs`` (its actions, or e.g. an agent's Decision)."""
    rewards: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    info: dict
    active: np.ndarray
    """``(n,)`` bool: the sub-envs whose step counts (the rest finished their episodes, or
    are being auto-reset by the env at this step: ``spend_autoreset``)."""
    lengths: np.ndarray
    """``(n,)`` int64 steps taken so far in each sub-env's current episode."""


def rollout(env: Any, policy: Callable[[np.ndarray], Any], episodes: int, *, seed: int,
            actions_of: Callable[[Any], np.ndarray] = lambda output: output,
            on_step: Callable[[RolloutStep], None] | None = None,
            on_episode: Callable[[int, float, int], None] | None = None,
            queue: bool = False, spend_autoreset: bool = False) -> list[float]:
    """Roll ``policy`` out on the vector env for ``episodes`` episodes; their returns, in
    the order they finish.

    The episodes are split evenly over the sub-envs (the first ``episodes % n`` run one
    more), so the result does not depend on which sub-env finishes first; ``queue=True``
    instead hands the next episode to whichever sub-env finishes one, until ``episodes``
    have started (``flair-rec collect``). ``policy(obs)`` returns the actions, or anything
    ``actions_of`` maps to the ``(n, m)`` actions; ``on_step`` sees every vector step,
    ``on_episode(i, return, length)`` every episode that sub-env ``i`` finishes. The env is
    reset with ``seed`` and left open. ``spend_autoreset``: see :class:`Stepper`; the
    sub-envs the env auto-resets at a step are not active in it.
    """
    n = env.num_envs
    quota = np.full(n, episodes // n)
    quota[: episodes % n] += 1
    obs, _ = env.reset(seed=seed)
    stepper = Stepper(env, spend_autoreset=spend_autoreset)
    finished = np.zeros(n, dtype=np.int64)
    counting = finished < quota  # the sub-envs whose current episode counts
    started = int(counting.sum())
    resetting = np.zeros(n, dtype=bool)  # auto-reset by the env at this step (spent)
    running = np.zeros(n)
    lengths = np.zeros(n, dtype=np.int64)
    returns: list[float] = []
    while counting.any():
        output = policy(obs)
        next_obs, _, rewards, terminated, truncated, info = stepper.step(actions_of(output))
        active = counting & ~resetting
        if on_step is not None:
            on_step(RolloutStep(obs, output, rewards, terminated, truncated, info, active,
                                lengths))
        running += np.where(active, rewards, 0.0)
        lengths += active
        done = terminated | truncated
        for i in np.flatnonzero(active & done):
            returns.append(float(running[i]))
            if on_episode is not None:
                on_episode(int(i), float(running[i]), int(lengths[i]))
            running[i], lengths[i] = 0.0, 0
            finished[i] += 1
            if queue:
                counting[i] = started < episodes
                started += int(counting[i])
            else:
                counting[i] = finished[i] < quota[i]
        if stepper.spends_autoreset:
            resetting = active & done
        obs = next_obs
    return returns


def rollout_returns(env: Any, policy: Callable[[np.ndarray], np.ndarray], episodes: int,
                    seed: int) -> float:
    """Mean return of ``episodes`` episodes of ``policy`` (obs -> (B, m) actions)."""
    return float(np.mean(rollout(env, policy, episodes, seed=seed)))
