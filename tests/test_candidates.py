"""The one candidate rule (flair_rec.candidates): hand-worked rows and a brute-force check."""

from __future__ import annotations

import numpy as np
import pytest

from flair_rec.candidates import candidates, fetch_size


def _ids(rows) -> np.ndarray:
    return np.asarray(rows, dtype=np.int64)


def test_m1_keeps_each_querys_nearest_even_when_repeated():
    # 3 queries, 1-NN each; queries 0 and 2 retrieve item 7
    neighbours = _ids([[[7], [2], [7]]])
    assert candidates(neighbours, per_query=1, distinct=False).tolist() == [[7, 2, 7]]


def test_distinct_takes_the_next_free_neighbour_of_the_later_query():
    neighbours = _ids([[[7, 1, 4], [7, 2, 9], [2, 7, 5]]])
    got = candidates(neighbours, per_query=1, distinct=True)
    assert got.tolist() == [[7, 2, 5]]  # query 1 skips 7, query 2 skips 2 and 7


def test_per_query_columns_stay_with_their_query_and_skip_exclusions():
    neighbours = _ids([[[5, 6, 7, 8], [6, 9, 10, 11]]])
    got = candidates(neighbours, per_query=2, distinct=True, exclude=[np.array([6])])
    assert got.tolist() == [[5, 7, 9, 10]]
    got = candidates(neighbours, per_query=2, distinct=False, exclude=[np.array([6])])
    assert got.tolist() == [[5, 7, 9, 10]]
    got = candidates(neighbours, per_query=2, distinct=False)
    assert got.tolist() == [[5, 6, 6, 9]]  # m = 1: query 1 keeps item 6 too


def test_a_query_that_runs_out_leaves_minus_one_in_its_columns():
    neighbours = _ids([[[3, -1], [-1, -1]], [[4, 5], [4, -1]]])
    got = candidates(neighbours, per_query=2, distinct=True)
    assert got.tolist() == [[3, -1, -1, -1], [4, 5, -1, -1]]


@pytest.mark.parametrize("distinct", [False, True])
@pytest.mark.parametrize("num_items, most_excluded", [(40, 6), (3000, 1500)],
                         ids=["few-exclusions", "many-exclusions"])  # both membership paths
def test_matches_brute_force_and_fetch_size_always_suffices(distinct, num_items, most_excluded):
    rng = np.random.default_rng(0)
    q, per_query = 4, 2
    points = rng.standard_normal((num_items, 3))
    for _ in range(50):
        queries = rng.standard_normal((q, 3))
        order = np.argsort(((queries[:, None] - points[None]) ** 2).sum(-1), axis=1)  # (q, N)
        excluded = rng.choice(num_items, size=rng.integers(0, most_excluded), replace=False)
        fetch = fetch_size(per_query, q, distinct=distinct, num_excluded=len(excluded),
                           num_items=num_items)
        got = candidates(order[None, :, :fetch], per_query=per_query, distinct=distinct,
                         exclude=[excluded])[0]
        want: list[int] = []
        banned = set(excluded.tolist())
        for near in order:  # the rule, written out over the whole catalog
            usable: list[int] = []
            for i in near.tolist():  # the first per_query usable items in order
                if i not in banned and not (distinct and i in want):
                    usable.append(i)
                if len(usable) == per_query:
                    break
            want += usable
        assert got.tolist() == want  # full rows: fetch_size left no column empty
        if distinct:
            assert len(set(want)) == q * per_query
