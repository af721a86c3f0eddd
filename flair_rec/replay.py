"""Preallocated numpy replay buffer (Stable-Baselines3 style).

Storage is numpy, allocated once; batches of B transitions are written with
one vectorised index operation and converted to torch tensors only when
sampled. The buffer is a ring: once full, the oldest transitions are
overwritten. ``state_dict`` holds only the filled part, in insertion order, so
a resumable checkpoint is no larger than the data it holds.

Typical use (the training loop)::

    buffer = ReplayBuffer(capacity, spec.obs_shape, spec.action_shape, spec.action_dtype,
                          query_shape=agent.query_shape)
    buffer.add(obs, decision.actions, rewards, next_obs, terminated, queries=decision.queries)
    batch = buffer.sample(config.batch_size, rng)
    metrics = agent.update(batch)
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from flair_rec.errors import CheckpointError

if TYPE_CHECKING:  # pragma: no cover
    import torch  # on first use: the buffer's numpy side is torch-free


class Batch(NamedTuple):
    """A sampled batch of transitions, as torch tensors."""

    obs: torch.Tensor  # (B, *obs_shape) float32
    actions: torch.Tensor  # (B, *action_shape) int64 positions or float32
    rewards: torch.Tensor  # (B,) float32
    next_obs: torch.Tensor  # (B, *obs_shape) float32
    terminated: torch.Tensor  # (B,) float32, 1.0 where the episode really ended
    queries: torch.Tensor | None  # (B, *query_shape) float32, or None without queries
    # (B, *candidate_shape) int64 catalog positions the stored queries retrieved when they
    # were executed, or None: FLAIR's critic targets score them instead of searching again
    candidates: torch.Tensor | None = None


_FIELDS = ("obs", "actions", "rewards", "next_obs", "terminated", "queries", "candidates")


class ReplayBuffer:
    """Ring buffer of transitions over preallocated numpy arrays."""

    def __init__(
        self,
        capacity: int,
        obs_shape: tuple[int, ...],
        action_shape: tuple[int, ...],
        action_dtype: np.dtype | type = np.int64,
        query_shape: tuple[int, ...] | None = None,
        *,
        candidate_shape: tuple[int, ...] | None = None,
        obs_dtype: np.dtype | type = np.float32,
    ) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.capacity = int(capacity)
        self.obs_shape = tuple(int(v) for v in obs_shape)
        self.action_shape = tuple(int(v) for v in action_shape)
        self.query_shape = None if query_shape is None else tuple(int(v) for v in query_shape)
        self.candidate_shape = (None if candidate_shape is None
                                else tuple(int(v) for v in candidate_shape))
        self.obs = np.zeros((self.capacity, *self.obs_shape), dtype=obs_dtype)
        self.next_obs = np.zeros((self.capacity, *self.obs_shape), dtype=obs_dtype)
        self.actions = np.zeros((self.capacity, *self.action_shape), dtype=action_dtype)
        self.rewards = np.zeros((self.capacity,), dtype=np.float32)
        self.terminated = np.zeros((self.capacity,), dtype=np.float32)
        self.queries = (
            None
            if self.query_shape is None
            else np.zeros((self.capacity, *self.query_shape), dtype=np.float32)
        )
        self.candidates = (
            None
            if self.candidate_shape is None
            else np.zeros((self.capacity, *self.candidate_shape), dtype=np.int64)
        )
        # fields a loaded checkpoint did not hold (written before they existed): the owner
        # recomputes them (``Trainer`` fills ``candidates`` from the stored queries)
        self.missing: set[str] = set()
        self.pos = 0  # next write position
        self.size = 0  # number of valid transitions

    def __len__(self) -> int:
        return self.size

    def add(
        self,
        obs: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_obs: np.ndarray,
        terminated: np.ndarray,
        queries: np.ndarray | None = None,
        candidates: np.ndarray | None = None,
    ) -> None:
        """Append a batch of B transitions (B = number of vector envs)."""
        obs = np.asarray(obs).reshape(-1, *self.obs_shape)
        batch = obs.shape[0]
        actions = np.asarray(actions).reshape(batch, *self.action_shape)
        rewards = np.asarray(rewards, dtype=np.float32).reshape(batch)
        next_obs = np.asarray(next_obs).reshape(batch, *self.obs_shape)
        terminated = np.asarray(terminated, dtype=np.float32).reshape(batch)
        if (queries is None) != (self.queries is None):
            raise ValueError(
                "queries must be given exactly when the buffer has a query_shape "
                f"(query_shape={self.query_shape})"
            )
        if (candidates is None) != (self.candidates is None):
            raise ValueError(
                "candidates must be given exactly when the buffer has a candidate_shape "
                f"(candidate_shape={self.candidate_shape})"
            )
        if batch > self.capacity:  # only the newest `capacity` survive
            keep = slice(batch - self.capacity, batch)
            obs, actions, rewards = obs[keep], actions[keep], rewards[keep]
            next_obs, terminated = next_obs[keep], terminated[keep]
            if queries is not None:
                queries = np.asarray(queries)[keep]
            if candidates is not None:
                candidates = np.asarray(candidates)[keep]
            batch = self.capacity
        index = (self.pos + np.arange(batch)) % self.capacity
        self.obs[index] = obs
        self.actions[index] = actions
        self.rewards[index] = rewards
        self.next_obs[index] = next_obs
        self.terminated[index] = terminated
        if self.queries is not None:
            self.queries[index] = np.asarray(queries, dtype=np.float32).reshape(
                batch, *self.query_shape
            )
        if self.candidates is not None:
            self.candidates[index] = np.asarray(candidates, dtype=np.int64).reshape(
                batch, *self.candidate_shape
            )
        self.pos = int((self.pos + batch) % self.capacity)
        self.size = int(min(self.size + batch, self.capacity))

    def sample(self, batch_size: int, rng: np.random.Generator) -> Batch:
        """Uniformly sample ``batch_size`` transitions (with replacement) as torch tensors."""
        import torch

        if self.size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        index = rng.integers(0, self.size, size=batch_size)
        return Batch(
            obs=torch.from_numpy(self.obs[index].astype(np.float32, copy=False)),
            actions=torch.from_numpy(self.actions[index]),
            rewards=torch.from_numpy(self.rewards[index]),
            next_obs=torch.from_numpy(self.next_obs[index].astype(np.float32, copy=False)),
            terminated=torch.from_numpy(self.terminated[index]),
            queries=None if self.queries is None else torch.from_numpy(self.queries[index]),
            candidates=(None if self.candidates is None
                        else torch.from_numpy(self.candidates[index])),
        )

    def _ordered(self) -> np.ndarray:
        """Indices of the valid transitions, oldest first."""
        if self.size < self.capacity:
            return np.arange(self.size)
        return (self.pos + np.arange(self.capacity)) % self.capacity

    def state_dict(self) -> dict:
        """The filled part of the buffer, oldest first (numpy arrays), plus its shape."""
        order = self._ordered()
        state: dict = {
            "capacity": self.capacity,
            "obs_shape": self.obs_shape,
            "action_shape": self.action_shape,
            "query_shape": self.query_shape,
            "candidate_shape": self.candidate_shape,
            "size": self.size,
        }
        for name in _FIELDS:
            array = getattr(self, name)
            state[name] = None if array is None else array[order].copy()
        return state

    def load_state_dict(self, state: dict) -> None:
        """Restore a ``state_dict``; the buffer must have the same shapes (capacity may differ)."""
        self.missing = set()
        for name in ("obs_shape", "action_shape", "query_shape", "candidate_shape"):
            if name == "candidate_shape" and "candidate_shape" not in state:
                continue  # a checkpoint from before candidates were stored: see below
            saved = state.get(name)
            saved = None if saved is None else tuple(saved)
            if saved != getattr(self, name):
                raise CheckpointError(
                    f"replay buffer: checkpoint {name}={saved} does not match {getattr(self, name)}"
                )
        size = int(state["size"])
        keep = slice(max(0, size - self.capacity), size)  # newest transitions if smaller now
        count = keep.stop - keep.start
        for name in _FIELDS:
            array = getattr(self, name)
            if array is None:
                continue
            if state.get(name) is None:
                self.missing.add(name)
                continue
            array[:count] = np.asarray(state[name])[keep]
        self.size = count
        self.pos = count % self.capacity
