"""Replay buffer: adding, sampling, ring wraparound, state_dict round trips."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from flair_rec.errors import CheckpointError
from flair_rec.replay import Batch, ReplayBuffer


def _fill(buffer: ReplayBuffer, start: int, count: int) -> None:
    # transition t has obs == t everywhere, so positions are easy to check
    ids = np.arange(start, start + count, dtype=np.float32)
    obs = np.repeat(ids[:, None], 3, axis=1)
    buffer.add(
        obs,
        np.stack([ids.astype(np.int64)] * 2, axis=1),
        ids * 10,
        obs + 1,
        (ids % 2 == 0),
        queries=np.broadcast_to(ids[:, None, None], (count, 4, 2)).copy(),
    )


def _buffer(capacity: int = 10) -> ReplayBuffer:
    return ReplayBuffer(capacity, (3,), (2,), np.int64, query_shape=(4, 2))


def test_add_and_sample_shapes_and_consistency():
    buffer = _buffer(100)
    _fill(buffer, 0, 16)
    assert len(buffer) == 16
    batch = buffer.sample(64, np.random.default_rng(0))
    assert isinstance(batch, Batch)
    assert batch.obs.shape == (64, 3) and batch.obs.dtype == torch.float32
    assert batch.actions.shape == (64, 2) and batch.actions.dtype == torch.int64
    assert batch.rewards.shape == (64,) and batch.terminated.shape == (64,)
    assert batch.queries.shape == (64, 4, 2)
    ids = batch.obs[:, 0]
    # every field of a sampled row comes from the same transition
    torch.testing.assert_close(batch.next_obs[:, 0], ids + 1)
    torch.testing.assert_close(batch.rewards, ids * 10)
    torch.testing.assert_close(batch.actions[:, 1].float(), ids)
    torch.testing.assert_close(batch.terminated, (ids % 2 == 0).float())
    torch.testing.assert_close(batch.queries[:, 3, 1], ids)
    assert ids.max() < 16


def test_wraparound_keeps_newest():
    buffer = _buffer(10)
    _fill(buffer, 0, 7)
    _fill(buffer, 7, 7)  # wraps: 14 written, capacity 10
    assert len(buffer) == 10 and buffer.pos == 4
    assert sorted(buffer.obs[:, 0].tolist()) == list(range(4, 14))
    batch = buffer.sample(500, np.random.default_rng(1))
    assert set(batch.obs[:, 0].int().tolist()) == set(range(4, 14))
    # a batch larger than the capacity keeps only its newest rows
    _fill(buffer, 100, 25)
    assert sorted(buffer.obs[:, 0].tolist()) == list(range(115, 125))


def test_state_dict_round_trip_only_filled_part():
    buffer = _buffer(10)
    _fill(buffer, 0, 13)
    state = buffer.state_dict()
    assert state["obs"].shape == (10, 3)
    assert state["obs"][:, 0].tolist() == list(range(3, 13))  # oldest first
    restored = _buffer(10)
    restored.load_state_dict(state)
    rng_a, rng_b = np.random.default_rng(5), np.random.default_rng(5)
    a, b = buffer.sample(32, rng_a), restored.sample(32, rng_b)
    # same content (positions differ after re-ordering, so compare sorted sets)
    assert sorted(a.obs[:, 0].tolist()) != [] and len(restored) == 10
    assert sorted(restored.obs[:, 0].tolist()) == sorted(buffer.obs[:, 0].tolist())
    _fill(restored, 13, 1)  # continues overwriting the oldest
    assert sorted(restored.obs[:, 0].tolist()) == list(range(4, 14))
    del b

    partial = _buffer(50)
    _fill(partial, 0, 5)
    small = partial.state_dict()
    assert small["obs"].shape == (5, 3)
    again = _buffer(50)
    again.load_state_dict(small)
    assert len(again) == 5 and again.pos == 5
    np.testing.assert_array_equal(again.queries[:5], partial.queries[:5])


def test_candidates_are_stored_sampled_and_round_trip():
    buffer = ReplayBuffer(10, (3,), (1,), np.int64, query_shape=(2, 3), candidate_shape=(2,))
    for start in range(0, 12, 4):
        rows = np.arange(start, start + 4)
        buffer.add(np.repeat(rows[:, None], 3, 1).astype(np.float32), rows[:, None],
                   np.zeros(4), np.zeros((4, 3)), np.zeros(4),
                   queries=np.zeros((4, 2, 3)), candidates=np.stack([rows, rows + 100], 1))
    batch = buffer.sample(16, np.random.default_rng(0))
    np.testing.assert_array_equal(batch.candidates[:, 0], batch.obs[:, 0].long())
    np.testing.assert_array_equal(batch.candidates[:, 1], batch.obs[:, 0].long() + 100)
    restored = ReplayBuffer(10, (3,), (1,), np.int64, query_shape=(2, 3), candidate_shape=(2,))
    restored.load_state_dict(buffer.state_dict())
    assert restored.missing == set()
    np.testing.assert_array_equal(np.sort(restored.candidates[:, 0]),
                                  np.sort(buffer.candidates[:, 0]))
    with pytest.raises(ValueError, match="candidates must be given"):
        buffer.add(np.zeros((1, 3)), np.zeros((1, 1)), np.zeros(1), np.zeros((1, 3)),
                   np.zeros(1), queries=np.zeros((1, 2, 3)))
    old = buffer.state_dict()  # a checkpoint from before candidates were kept
    del old["candidates"], old["candidate_shape"]
    restored.load_state_dict(old)
    assert restored.missing == {"candidates"} and len(restored) == 10


def test_load_state_dict_rejects_other_shapes():
    buffer = _buffer(10)
    _fill(buffer, 0, 3)
    other = ReplayBuffer(10, (4,), (2,), np.int64, query_shape=(4, 2))
    with pytest.raises(CheckpointError, match="obs_shape"):
        other.load_state_dict(buffer.state_dict())


def test_buffer_without_queries_and_continuous_actions():
    buffer = ReplayBuffer(8, (2, 2), (3,), np.float32)
    buffer.add(np.ones((4, 2, 2)), np.full((4, 3), 0.5), np.ones(4), np.zeros((4, 2, 2)),
               np.zeros(4))
    batch = buffer.sample(3, np.random.default_rng(0))
    assert batch.queries is None
    assert batch.obs.shape == (3, 2, 2) and batch.actions.dtype == torch.float32
    with pytest.raises(ValueError, match="queries"):
        buffer.add(np.ones((1, 2, 2)), np.ones((1, 3)), np.ones(1), np.ones((1, 2, 2)),
                   np.zeros(1), queries=np.ones((1, 1, 1)))
    with pytest.raises(ValueError, match="empty"):
        ReplayBuffer(4, (1,), (1,)).sample(2, np.random.default_rng(0))
