"""Retrieval diagnostics: hand-made item values, candidates and queries -> exact figures."""

from __future__ import annotations

import numpy as np
import pytest

from flair_rec.diagnostics import RetrievalDiagnostics, item_value_function


def _values(states: np.ndarray) -> np.ndarray:
    # 12 items; item j is worth j / 12 in state row 0 and (12 - j) / 12 in every other row
    rows = []
    for s in states:
        j = np.arange(12, dtype=np.float64)
        rows.append(j / 12 if s[0] == 0 else (12 - j) / 12)
    return np.stack(rows)


def test_figures_match_a_hand_computed_batch() -> None:
    states = np.array([[0.0], [1.0]])
    candidates = np.array([[11, 3], [5, -1]])  # row 0 holds the best item; row 1 pads
    scores = np.array([[0.1, 0.9], [0.5, 0.0]])  # row 0 picks item 3: a miss; row 1 a hit
    queries = np.array([[[0.0], [1.0]], [[2.0], [3.0]]])
    teacher = lambda s: np.array([11, 1])  # noqa: E731 - row 0 best, row 1 worth 11/12
    diag = RetrievalDiagnostics(_values, np.array([0.0]), np.array([4.0]), teacher)
    diag.observe(states, candidates, scores, queries)
    out = diag.summary()
    # row 0: best candidate 11 (11/12 of best 11/12 -> 1, rank 1); row 1: item 5 worth 7/12
    # of the best 12/12, rank 6 (items 0..4 are better)
    assert out["best_candidate_ratio"] == pytest.approx((1.0 + 7 / 12) / 2)
    assert out["best_candidate_rank"] == pytest.approx(3.5)  # median of 1 and 6
    assert out["top10_share"] == pytest.approx(1.0)  # 11 and 5 are each in their top 10
    assert out["selection_hit_rate"] == pytest.approx(0.5)
    assert out["teacher_ratio"] == pytest.approx((1.0 + 11 / 12) / 2)
    assert out["distinct_per_1000"] == pytest.approx(3 * 1000 / 2)
    # std over the 2 decisions per slot: 1.0 in both slots, range 4 -> 0.25
    assert out["query_spread"] == pytest.approx(0.25)


def test_inactive_rows_are_ignored_and_empty_summary_is_none() -> None:
    diag = RetrievalDiagnostics(_values)
    assert all(v is None for v in diag.summary().values())
    diag.observe(np.array([[0.0], [1.0]]), np.array([[0], [0]]), None, None,
                 active=np.array([True, False]))
    out = diag.summary()
    assert out["best_candidate_ratio"] == pytest.approx(0.0)  # item 0 is worth 0 in row 0
    assert out["selection_hit_rate"] is None and out["query_spread"] is None


def test_item_value_function_finds_recsim_values() -> None:
    import flair_rec.envs

    env = flair_rec.envs.make_vector("FlairRec/RecSim-v0", 2, seed=0, num_items=50, dim=4)
    values = item_value_function(env)
    assert callable(values)
    obs, _ = env.reset(seed=0)
    table = values(obs)
    assert table.shape == (2, 50)
    best = env.best_item(obs)
    np.testing.assert_array_equal(table.argmax(axis=1), best)
    env.close()


def test_large_catalogs_take_apart_a_bounded_number_of_rows_per_call():
    """Over N items one call values at most VALUES_PER_CALL // N rows (the first active
    ones): the cost of an evaluation's diagnostics stays bounded as the catalog grows."""
    from flair_rec.diagnostics import VALUES_PER_CALL, RetrievalDiagnostics

    n = VALUES_PER_CALL // 3  # three rows a call
    seen: list[int] = []

    def values(states: np.ndarray) -> np.ndarray:
        seen.append(len(states))
        return np.tile(np.arange(n, dtype=np.float32), (len(states), 1))

    diagnostics = RetrievalDiagnostics(values, num_items=n)
    ids = np.tile(np.array([[n - 1, 0]]), (8, 1))
    active = np.array([False, True, True, True, True, True, True, True])
    diagnostics.observe(np.zeros((8, 2)), ids, np.ones((8, 2)), None, active)
    assert seen == [3] and len(diagnostics.ratios[0]) == 3
    RetrievalDiagnostics(values).observe(np.zeros((8, 2)), ids, np.ones((8, 2)), None)
    assert seen == [3, 8]  # no catalog size given: every row
