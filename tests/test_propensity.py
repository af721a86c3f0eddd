"""Exact epsilon-mixing slate propensities: Monte Carlo and enumeration checks."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from flair_rec.errors import UsageError
from flair_rec.propensity import (
    conditional_expectations,
    greedy_slates,
    position_marginals,
    prefix_probabilities,
    sample_slates,
    slate_probability,
    uniform_prefix_probabilities,
)

NUM_ITEMS = 20
# k = 4 with a duplicate: item 7 appears twice (best copy 0.8) -> greedy order 2, 7, 11.
CANDIDATE_IDS = np.array([7, 2, 7, 11], dtype=np.int64)
CANDIDATE_SCORES = np.array([0.3, 0.9, 0.8, 0.1], dtype=np.float32)
EPSILON = 0.35
SAMPLES = 200_000
SIGMAS = 5.0  # binomial tolerance per cell; many cells are compared, so 5 rather than 4

CASES = [
    # (pool, m, exclude): the catalog case with 11 excluded leaves only 2 candidates, so
    # m = 3 exercises the fallback (uniform draw once every candidate is in the slate).
    ("candidates", 1, [4]),
    ("candidates", 2, [4, 15]),
    ("candidates", 3, [15]),
    ("catalog", 1, [11]),
    ("catalog", 2, [4, 15]),
    ("catalog", 3, [11, 4]),
]


def _batch(n: int):
    return np.tile(CANDIDATE_IDS, (n, 1)), np.tile(CANDIDATE_SCORES, (n, 1))


def _binomial_ok(count: np.ndarray, p: np.ndarray, n: int) -> np.ndarray:
    sigma = np.sqrt(np.maximum(p * (1.0 - p), 1.0 / n) / n)
    return np.abs(count / n - p) <= SIGMAS * sigma


@pytest.mark.parametrize(("pool", "m", "exclude"), CASES)
def test_monte_carlo_matches_exact_propensities(pool: str, m: int, exclude: list[int]) -> None:
    ids, scores = _batch(SAMPLES)
    rng = np.random.default_rng(1234 + m)
    sample = sample_slates(
        ids,
        scores,
        m=m,
        epsilon=EPSILON,
        pool=pool,
        num_items=NUM_ITEMS,
        rng=rng,
        exclude=[exclude] * SAMPLES,
    )
    slate = sample.slate
    assert slate.shape == (SAMPLES, m) and slate.dtype == np.int64
    # never an excluded item, never a repeat, always in the pool
    assert not np.isin(slate, exclude).any()
    assert all(len(set(row)) == m for row in np.unique(slate, axis=0))
    if pool == "candidates":
        assert np.isin(slate, [2, 7, 11]).all()

    # whole ordered slates: empirical frequency vs slate_pscore
    distinct, first, counts = np.unique(slate, axis=0, return_index=True, return_counts=True)
    pscore = sample.slate_pscore[first]
    assert np.all(pscore > 0)
    assert _binomial_ok(counts, pscore, SAMPLES).all()
    # the same slate always gets the same probability (rows share one context)
    _, inverse = np.unique(slate, axis=0, return_inverse=True)
    np.testing.assert_allclose(sample.slate_pscore, pscore[inverse.ravel()])

    # item at position: empirical frequency vs the exact marginal
    for j in range(m):
        items, first, counts = np.unique(slate[:, j], return_index=True, return_counts=True)
        marginal = sample.pscore_item_position[first, j]
        assert _binomial_ok(counts, marginal, SAMPLES).all(), (j, items, counts, marginal)
        # items never drawn at j must have (almost) no mass there
        unseen = np.setdiff1d(np.arange(NUM_ITEMS), items)
        if unseen.size:
            one = np.ones((unseen.size, 1), dtype=np.int64)
            probe = np.repeat(slate[first[:1]], unseen.size, axis=0)
            probe[:, j] = unseen
            ids_u, scores_u = _batch(unseen.size)
            unseen_mass = position_marginals(
                probe,
                ids_u,
                scores_u,
                epsilon=EPSILON,
                pool=pool,
                num_items=NUM_ITEMS,
                exclude=[exclude] * len(one),
            )
            assert unseen_mass[:, j].sum() < 20.0 / SAMPLES


def _every_slate(pool: str, m: int):
    """Every slate of m items a small case can draw, with the case's candidates repeated for
    each: ``(items, slates, ids, scores, kwargs)``. Its 5 candidates hold a duplicate (3, best
    copy 0.95) and faiss padding; in the catalog pool 2 of the 8 items are excluded, so only 2
    candidates are left and the fallback is exercised."""
    num_items = 8
    ids = np.array([[3, 5, 3, -1, 1]])
    scores = np.array([[0.5, 0.9, 0.95, 2.0, 0.1]])
    exclude = [6, 1] if pool == "catalog" else [6]
    items = [1, 3, 5] if pool == "candidates" else [i for i in range(num_items) if i not in exclude]
    slates = np.array(list(itertools.permutations(items, m)), dtype=np.int64)
    n = len(slates)
    kwargs = dict(epsilon=0.3, pool=pool, num_items=num_items, exclude=[exclude] * n)
    return items, slates, np.repeat(ids, n, 0), np.repeat(scores, n, 0), kwargs


@pytest.mark.parametrize("pool", ["candidates", "catalog"])
@pytest.mark.parametrize("m", [1, 2, 3])
def test_enumerated_slates_sum_to_one_and_marginals_are_exact(pool: str, m: int) -> None:
    items, slates, ids_b, scores_b, kwargs = _every_slate(pool, m)
    probability = slate_probability(slates, ids_b, scores_b, **kwargs)
    assert probability.sum() == pytest.approx(1.0, abs=1e-12)
    marginals = position_marginals(slates, ids_b, scores_b, **kwargs)
    for j in range(m):
        for item in items:
            rows = slates[:, j] == item
            np.testing.assert_allclose(marginals[rows, j], probability[rows].sum(), atol=1e-12)
        # each position holds exactly one item
        _, first = np.unique(slates[:, j], return_index=True)
        assert marginals[first, j].sum() == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize("pool", ["candidates", "catalog"])
@pytest.mark.parametrize("m", [1, 2, 3])
def test_prefix_probabilities_are_sums_over_completions(pool: str, m: int) -> None:
    """P(slate[:j+1]) = sum of P(slate) over every completion; last column = slate_pscore."""
    _, slates, ids_b, scores_b, kwargs = _every_slate(pool, m)
    n = len(slates)
    probability = slate_probability(slates, ids_b, scores_b, **kwargs)
    prefix = prefix_probabilities(slates, ids_b, scores_b, **kwargs)
    assert prefix.shape == (n, m)
    np.testing.assert_array_equal(prefix[:, -1], probability)
    assert (np.diff(prefix, axis=1) <= 0).all()
    for j in range(m):
        for b in range(n):
            same = (slates[:, : j + 1] == slates[b, : j + 1]).all(axis=1)
            assert prefix[b, j] == pytest.approx(probability[same].sum(), abs=1e-14)
    rng = np.random.default_rng(3)
    sample = sample_slates(ids_b, scores_b, m=m, rng=rng, **kwargs)
    np.testing.assert_array_equal(sample.pscore_cascade[:, -1], sample.slate_pscore)
    np.testing.assert_array_equal(
        sample.pscore_cascade, prefix_probabilities(sample.slate, ids_b, scores_b, **kwargs))


@pytest.mark.parametrize("pool", ["candidates", "catalog"])
def test_conditional_expectations_by_enumeration(pool: str) -> None:
    """E[v(a_j) | slate[:j]] = sum_a P(slate[:j] + a) v(a) / P(slate[:j]), by enumeration."""
    num_items, m = 7, 3
    ids = np.array([[3, 5, 3, -1]])
    scores = np.array([[0.5, 0.9, 0.95, 2.0]])  # two valid candidates: the catalog falls back
    values = np.random.default_rng(0).normal(size=(num_items, 2))
    items = [3, 5] if pool == "candidates" else list(range(num_items))
    size = min(m, len(items))
    slates = np.array(list(itertools.permutations(items, size)), dtype=np.int64)
    n = len(slates)
    kwargs = dict(epsilon=0.3, pool=pool, num_items=num_items)
    ids_b, scores_b = np.repeat(ids, n, 0), np.repeat(scores, n, 0)
    prefix = prefix_probabilities(slates, ids_b, scores_b, **kwargs)
    got = conditional_expectations(values, slates, ids_b, scores_b, **kwargs)
    for b in range(n):
        for j in range(size):
            same = (slates[:, :j] == slates[b, :j]).all(axis=1)
            # rows sharing the prefix slate[:j]: one per choice at j (first occurrence)
            _, first = np.unique(slates[same, j], return_index=True)
            rows = np.flatnonzero(same)[first]
            before = 1.0 if j == 0 else prefix[b, j - 1]
            expected = (prefix[rows, j, None] * values[slates[rows, j]]).sum(axis=0) / before
            np.testing.assert_allclose(got[b, j], expected, atol=1e-12)


def test_uniform_prefix_probabilities() -> None:
    prefix = uniform_prefix_probabilities(10, 3, batch=2)
    np.testing.assert_allclose(prefix, [[1 / 10, 1 / 90, 1 / 720]] * 2, rtol=1e-15)


def test_single_item_formula() -> None:
    ids = np.array([[4, 9, 1]])
    scores = np.array([[0.2, 0.7, 0.1]])
    eps, n_items = 0.2, 10
    for pool, pool_size in (("candidates", 3), ("catalog", n_items)):
        for item in range(n_items):
            slate = np.array([[item]])
            expected = (1 - eps) * (item == 9) + eps / pool_size * (
                pool == "catalog" or item in (4, 9, 1)
            )
            got = slate_probability(slate, ids, scores, epsilon=eps, pool=pool, num_items=n_items)
            marg = position_marginals(slate, ids, scores, epsilon=eps, pool=pool, num_items=n_items)
            assert got[0] == pytest.approx(expected) and marg[0, 0] == pytest.approx(expected)


@pytest.mark.parametrize("pool", ["candidates", "catalog"])
def test_epsilon_zero_is_greedy_with_probability_one(pool: str) -> None:
    rng = np.random.default_rng(0)
    ids = rng.integers(0, 50, size=(64, 6))
    scores = rng.normal(size=(64, 6)).astype(np.float32)
    ids[:, 5] = ids[:, 0]  # a duplicate in every row
    m = 3
    sample = sample_slates(ids, scores, m=m, epsilon=0.0, pool=pool, num_items=50, rng=rng)
    expected = greedy_slates(ids, scores, m=m, pool=pool, num_items=50)
    np.testing.assert_array_equal(sample.slate, expected)
    np.testing.assert_array_equal(sample.slate_pscore, 1.0)
    np.testing.assert_array_equal(sample.pscore_item_position, 1.0)
    # any other slate has probability 0 under the deterministic target
    other = expected[:, ::-1].copy()
    assert np.all(
        slate_probability(other, ids, scores, epsilon=0.0, pool=pool, num_items=50) == 0.0
    )
    # greedy = best unique candidate first, ranked by the best score of duplicates
    for b in range(8):
        best = {}
        for item, score in zip(ids[b], scores[b], strict=True):
            best[item] = max(best.get(item, -np.inf), score)
        top = sorted(best, key=lambda item: -best[item])[:m]
        assert list(expected[b]) == top


def test_batched_rows_equal_row_by_row() -> None:
    rng = np.random.default_rng(5)
    ids = rng.integers(0, 30, size=(40, 5))
    scores = rng.normal(size=(40, 5))
    exclude = [rng.choice(30, size=int(rng.integers(0, 4)), replace=False) for _ in range(40)]
    sample = sample_slates(
        ids, scores, m=3, epsilon=0.5, pool="catalog", num_items=30, rng=rng, exclude=exclude
    )
    for b in range(40):
        one = dict(epsilon=0.5, pool="catalog", num_items=30, exclude=[exclude[b]])
        p = slate_probability(sample.slate[b : b + 1], ids[b : b + 1], scores[b : b + 1], **one)
        q = position_marginals(sample.slate[b : b + 1], ids[b : b + 1], scores[b : b + 1], **one)
        assert p[0] == pytest.approx(sample.slate_pscore[b])
        np.testing.assert_allclose(q[0], sample.pscore_item_position[b])
        assert not np.isin(sample.slate[b], exclude[b]).any()


def test_padded_exclusion_matrix_equals_lists() -> None:
    ids = np.array([[1, 2, 3], [4, 5, 6]])
    scores = np.array([[3.0, 2.0, 1.0], [1.0, 2.0, 3.0]])
    slates = np.array([[2, 3], [5, 4]])
    matrix = np.array([[1, -1], [6, 6]])
    lists = [[1], [6]]
    kw = dict(epsilon=0.4, pool="catalog", num_items=10)
    np.testing.assert_allclose(
        slate_probability(slates, ids, scores, exclude=matrix, **kw),
        slate_probability(slates, ids, scores, exclude=lists, **kw),
    )
    # an excluded item has probability 0 anywhere
    bad = np.array([[1, 2], [4, 6]])
    assert np.all(position_marginals(bad, ids, scores, exclude=lists, **kw)[[0, 1], [0, 1]] == 0)


def test_bad_settings_raise_usage_errors() -> None:
    ids = np.array([[1, 2]])
    scores = np.array([[0.1, 0.2]])
    rng = np.random.default_rng(0)
    with pytest.raises(UsageError, match="pool"):
        sample_slates(ids, scores, m=1, epsilon=0.1, pool="everything", num_items=5, rng=rng)
    with pytest.raises(UsageError, match="epsilon"):
        sample_slates(ids, scores, m=1, epsilon=1.5, pool="catalog", num_items=5, rng=rng)
    with pytest.raises(UsageError, match="fewer than the slate size m=3"):
        sample_slates(ids, scores, m=3, epsilon=0.1, pool="candidates", num_items=5, rng=rng)
    with pytest.raises(UsageError, match="outside the catalog"):
        slate_probability(np.array([[1]]), np.array([[9]]), scores[:, :1], epsilon=0.1, num_items=5)
    with pytest.raises(UsageError, match="does not match"):
        position_marginals(np.array([[1]]), ids, scores[:, :1], epsilon=0.1, num_items=5)
