"""Exact propensities of epsilon-mixing slates (numpy only, no torch).

The acting policy (docs/propensities.md) fills slate positions ``j = 0..m-1`` in order:

* with probability ``1 - epsilon`` it takes the *greedy* item: the highest-scored
  candidate not yet in the slate;
* with probability ``epsilon`` it takes a uniform draw from the *pool* minus the
  items already in the slate. The pool is ``"candidates"`` (the retrieved
  candidates) or ``"catalog"`` (all ``num_items`` items).

Definitions used by every function here (the sampler and the probabilities
share them, so they agree exactly):

* **Candidates.** Per row, ``candidate_ids`` may hold duplicates (several
  queries map to one item) and ``-1`` (faiss pads with ``-1`` when fewer items
  exist); ``-1``/negative ids are dropped, a duplicate keeps its best score, and
  excluded ids are removed. The remaining unique candidates are ranked by score,
  highest first; ties go to the earlier column of ``candidate_ids``.
* **Exclusions.** ``exclude`` lists per-row item ids that may not be
  recommended (already seen); they are removed from the candidates *and* from
  the pool.
* **Fallback.** When every candidate is already in the slate (only possible
  with the catalog pool, and only if fewer than ``m`` candidates are valid), the
  greedy choice does not exist and the position is filled by the pool's uniform
  draw with probability 1.
* Each row needs at least ``m`` items in its pool (after exclusions); otherwise
  a :class:`~flair_rec.errors.UsageError` is raised.

``slate_pscore`` is the probability of the whole ordered slate: the product of
the per-position conditional probabilities. ``pscore_cascade[b, j]`` is the
probability of the slate's prefix ``slate[b, :j+1]`` (the product of the first
``j + 1`` conditionals; its last entry is ``slate_pscore``), what the
reward-interaction (cascade) estimators need. ``pscore_item_position[b, j]`` is
the *marginal* probability that item ``slate[b, j]`` sits at position ``j``,
summed over everything that can happen at positions ``< j`` (what independent /
position-wise IPS needs). For ``m = 1`` both equal
``p(a) = (1 - eps) * 1[a = greedy] + eps / |pool| * 1[a in pool]``.

Method for the exact marginals (``position_marginals``). Because every slate
item is in the pool, the number of pool items left before position ``i`` is
``R_i = |pool| - i`` whatever happened earlier. For an item ``a`` that is the
candidate of greedy rank ``t`` (0-based), the event "``a`` is the greedy choice
at position ``j``" is "the ``t`` better candidates are all in the slate and
``a`` is not". While ``a`` is not in the slate, the greedy step always takes one
of the better candidates still free (which one does not matter), and a uniform
draw takes one of them, or ``a``, or one of the other items, with probabilities
proportional to their counts. So the exact marginal follows from a Markov chain
over ``u`` = how many of the ``t`` better candidates are taken, restricted to
paths on which ``a`` is still free -- ``O(m^2)`` work per (row, position), no
enumeration of slates. A non-candidate ``a`` (catalog pool) uses the same chain
with ``t`` = number of valid candidates; once all candidates are taken the
position is the fallback uniform draw. Items excluded or outside the pool have
marginal 0. Target-policy probabilities for off-policy evaluation use the same
functions; ``epsilon = 0`` gives a deterministic target (probability 1 for the
greedy slate, 0 otherwise).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from flair_rec.errors import UsageError

POOLS = ("candidates", "catalog")

ExcludeLike = np.ndarray | Sequence[Sequence[int] | np.ndarray | None] | None


class SlateSample(NamedTuple):
    """A batch of sampled slates with their exact propensities."""

    slate: np.ndarray  # (B, m) int64 item ids, in position order
    slate_pscore: np.ndarray  # (B,) float64 probability of the whole ordered slate
    pscore_item_position: np.ndarray  # (B, m) float64 marginal of slate[b, j] at position j
    pscore_cascade: np.ndarray  # (B, m) float64 probability of the prefix slate[b, :j+1]


class _Rows(NamedTuple):
    """Per-row candidate ranking, exclusions and pool size (internal)."""

    ranked: np.ndarray  # (B, k) int64 unique valid candidates, best first; -1 padding
    num_candidates: np.ndarray  # (B,) int64 number of valid entries in ``ranked``
    excluded: np.ndarray  # (B, e) int64 sorted unique excluded ids in [0, N); -1 padding
    pool_size: np.ndarray  # (B,) int64 |pool| after exclusions


def _check_settings(epsilon: float, pool: str, num_items: int, m: int | None = None) -> None:
    if pool not in POOLS:
        raise UsageError(f"pool must be one of {', '.join(POOLS)}, got {pool!r}")
    if not 0.0 <= float(epsilon) <= 1.0:
        raise UsageError(f"epsilon must be in [0, 1], got {epsilon}")
    if int(num_items) < 1:
        raise UsageError(f"num_items must be >= 1, got {num_items}")
    if m is not None and int(m) < 1:
        raise UsageError(f"slate size m must be >= 1, got {m}")


def _exclusion_matrix(exclude: ExcludeLike, batch: int, num_items: int) -> np.ndarray:
    """Per-row exclusions as a (B, e) int64 matrix: sorted, unique, -1 padded at the end."""
    if exclude is None:
        return np.full((batch, 0), -1, dtype=np.int64)
    if isinstance(exclude, np.ndarray) and exclude.ndim == 2:
        matrix = exclude.astype(np.int64, copy=True)
    else:
        if len(exclude) != batch:
            raise UsageError(f"exclude has {len(exclude)} rows, expected {batch}")
        rows = [np.asarray([] if row is None else row, dtype=np.int64).ravel() for row in exclude]
        width = max((len(row) for row in rows), default=0)
        matrix = np.full((batch, width), -1, dtype=np.int64)
        for b, row in enumerate(rows):
            matrix[b, : len(row)] = row
    if matrix.shape[0] != batch:
        raise UsageError(f"exclude has {matrix.shape[0]} rows, expected {batch}")
    # ids outside the catalog can never be recommended anyway: drop them.
    matrix[(matrix < 0) | (matrix >= num_items)] = -1
    if matrix.shape[1] == 0:
        return matrix
    big = np.iinfo(np.int64).max
    matrix = np.sort(np.where(matrix < 0, big, matrix), axis=1)  # (B, e), padding last
    duplicate = np.zeros_like(matrix, dtype=bool)
    duplicate[:, 1:] = matrix[:, 1:] == matrix[:, :-1]
    matrix[duplicate] = big
    matrix = np.sort(matrix, axis=1)
    matrix[matrix == big] = -1
    keep = int((matrix >= 0).sum(axis=1).max())
    return matrix[:, :keep]


def _prepare(
    candidate_ids: np.ndarray,
    candidate_scores: np.ndarray,
    *,
    pool: str,
    num_items: int,
    exclude: ExcludeLike,
) -> _Rows:
    ids = np.asarray(candidate_ids)
    scores = np.asarray(candidate_scores, dtype=np.float64)
    if ids.ndim != 2:
        raise UsageError(f"candidate_ids must have shape (B, k), got {ids.shape}")
    if scores.shape != ids.shape:
        raise UsageError(
            f"candidate_scores shape {scores.shape} does not match candidate_ids {ids.shape}"
        )
    ids = ids.astype(np.int64, copy=False)
    if np.any(ids >= num_items):
        bad = int(ids[ids >= num_items][0])
        raise UsageError(f"candidate id {bad} is outside the catalog (num_items={num_items})")
    batch, k = ids.shape
    excluded = _exclusion_matrix(exclude, batch, num_items)

    valid = ids >= 0  # (B, k)
    if excluded.shape[1]:
        valid &= ~np.any(ids[:, :, None] == excluded[:, None, :], axis=2)
    # A duplicate is dropped unless it is the best copy (highest score, then earliest column).
    column = np.arange(k)
    same = ids[:, :, None] == ids[:, None, :]  # (B, k, k): [b, i, i2] ids equal
    better = (scores[:, None, :] > scores[:, :, None]) | (
        (scores[:, None, :] == scores[:, :, None]) & (column[None, None, :] < column[None, :, None])
    )
    valid &= ~np.any(same & better & valid[:, None, :], axis=2)

    # Rank: valid first, then score descending, then column ascending (stable sort).
    key = np.where(valid, -scores, np.inf)
    order = np.argsort(key, axis=1, kind="stable")  # (B, k)
    ranked = np.take_along_axis(np.where(valid, ids, -1), order, axis=1)
    num_candidates = valid.sum(axis=1).astype(np.int64)
    if pool == "candidates":
        pool_size = num_candidates
    else:
        pool_size = num_items - (excluded >= 0).sum(axis=1).astype(np.int64)
    return _Rows(ranked, num_candidates, excluded, pool_size)


def _check_pool(rows: _Rows, m: int, pool: str) -> None:
    short = np.flatnonzero(rows.pool_size < m)
    if short.size:
        b = int(short[0])
        raise UsageError(
            f"row {b}: the {pool} pool has {int(rows.pool_size[b])} items after exclusions, "
            f"fewer than the slate size m={m}"
        )


def _greedy(rows: _Rows, prefix: np.ndarray) -> np.ndarray:
    """Greedy item given the slate prefix: best candidate not in it, -1 if none. (B,)"""
    used = rows.ranked < 0  # (B, k) padding counts as unavailable
    if prefix.shape[1]:
        used = used | np.any(rows.ranked[:, :, None] == prefix[:, None, :], axis=2)
    free = ~used
    first = np.argmax(free, axis=1)  # first free rank
    has = free.any(axis=1)
    return np.where(has, rows.ranked[np.arange(len(first)), first], -1)


def _in_pool(rows: _Rows, items: np.ndarray, pool: str, num_items: int) -> np.ndarray:
    """Whether each item (B,) is in its row's pool (after exclusions). (B,) bool"""
    if pool == "candidates":
        return np.any(rows.ranked == items[:, None], axis=1)
    inside = (items >= 0) & (items < num_items)
    if rows.excluded.shape[1]:
        inside &= ~np.any(rows.excluded == items[:, None], axis=1)
    return inside


def _uniform_catalog(rng: np.random.Generator, forbidden: np.ndarray, free: np.ndarray):
    """Uniform draw from {0..N-1} minus ``forbidden`` per row.

    forbidden: (B, f) int64 distinct ids in [0, N), -1 padding; free: (B,) count of allowed ids.
    Draw r uniform in [0, free) and return the r-th allowed id: walking the sorted forbidden
    ids upwards, each one at or below the running answer shifts it by one.
    """
    answer = (rng.random(len(free)) * free).astype(np.int64)
    answer = np.minimum(answer, free - 1)
    big = np.iinfo(np.int64).max
    ordered = np.sort(np.where(forbidden < 0, big, forbidden), axis=1)
    for column in range(ordered.shape[1]):
        answer += ordered[:, column] <= answer
    return answer


def _uniform_candidates(rng: np.random.Generator, rows: _Rows, prefix: np.ndarray) -> np.ndarray:
    """Uniform draw from the valid candidates not in the prefix. (B,)"""
    free = rows.ranked >= 0
    if prefix.shape[1]:
        free &= ~np.any(rows.ranked[:, :, None] == prefix[:, None, :], axis=2)
    count = free.sum(axis=1)
    pick = np.minimum((rng.random(len(count)) * count).astype(np.int64), count - 1)
    # the pick-th free column: first column where the running count of free exceeds pick
    column = np.argmax(np.cumsum(free, axis=1) > pick[:, None], axis=1)
    return rows.ranked[np.arange(len(column)), column]


class EpsilonMixing:
    """The epsilon-mixing slate policy over one batch of candidates (module docstring).

    Made once from ``(B, k)`` candidate ids and scores (ranked, deduplicated, excluded ids
    dropped), it draws slates (:meth:`sample`) and gives the exact probabilities of given
    ones: of the whole slate, of each prefix, of each item at its position, and expected
    values at each position. The module's functions are each one use of it.
    """

    def __init__(self, candidate_ids: np.ndarray, candidate_scores: np.ndarray, *,
                 epsilon: float, pool: str = "candidates", num_items: int,
                 exclude: ExcludeLike = None, m: int | None = None) -> None:
        _check_settings(epsilon, pool, num_items, m)
        self.epsilon, self.pool, self.num_items = epsilon, pool, num_items
        self.rows = _prepare(candidate_ids, candidate_scores, pool=pool, num_items=num_items,
                             exclude=exclude)

    def given(self, slate: np.ndarray) -> np.ndarray:
        """A given slate as (B, m) int64 (a (B,) slate: m = 1), checked against the batch."""
        batch = self.rows.ranked.shape[0]
        slate = np.asarray(slate)
        if slate.ndim == 1:
            slate = slate[:, None]
        if slate.ndim != 2 or slate.shape[0] != batch:
            raise UsageError(f"slate must have shape (B={batch}, m), got {slate.shape}")
        slate = slate.astype(np.int64, copy=False)
        _check_pool(self.rows, slate.shape[1], self.pool)
        return slate

    def sample(self, m: int, rng: np.random.Generator) -> SlateSample:
        """Slates (B, m) drawn by epsilon-mixing, with their exact propensities."""
        rows, pool, epsilon = self.rows, self.pool, self.epsilon
        _check_pool(rows, m, pool)
        batch = rows.ranked.shape[0]
        slate = np.full((batch, m), -1, dtype=np.int64)
        for j in range(m):
            prefix = slate[:, :j]
            greedy = _greedy(rows, prefix)
            if pool == "candidates":
                uniform = _uniform_candidates(rng, rows, prefix)
            else:
                forbidden = np.concatenate([rows.excluded, prefix], axis=1)
                uniform = _uniform_catalog(rng, forbidden, rows.pool_size - j)
            explore = (rng.random(batch) < epsilon) | (greedy < 0)
            slate[:, j] = np.where(explore, uniform, greedy)
        cascade = self.prefix_probabilities(slate)
        return SlateSample(slate, cascade[:, -1].copy(), self.position_marginals(slate),
                           cascade)

    def greedy(self, m: int) -> np.ndarray:
        """The epsilon = 0 slate (B, m) int64 (see :func:`greedy_slates`)."""
        rows = self.rows
        _check_pool(rows, m, self.pool)
        batch = rows.ranked.shape[0]
        slate = np.full((batch, m), -1, dtype=np.int64)
        for j in range(m):
            greedy = _greedy(rows, slate[:, :j])
            if np.any(greedy < 0):
                forbidden = np.concatenate([rows.excluded, slate[:, :j]], axis=1)
                lowest = _uniform_catalog(_ZeroRng(), forbidden, rows.pool_size - j)
                greedy = np.where(greedy < 0, lowest, greedy)
            slate[:, j] = greedy
        return slate

    def prefix_probabilities(self, slate: np.ndarray) -> np.ndarray:
        """P(slate[:, :j+1]) for j = 0..m-1: running products of the conditionals. (B, m)"""
        rows, epsilon = self.rows, self.epsilon
        batch, m = slate.shape
        prefix_probability = np.empty((batch, m), dtype=np.float64)
        probability = np.ones(batch, dtype=np.float64)
        for j in range(m):
            prefix = slate[:, :j]
            item = slate[:, j]
            greedy = _greedy(rows, prefix)
            allowed = _in_pool(rows, item, self.pool, self.num_items)
            if j:
                allowed &= ~np.any(prefix == item[:, None], axis=1)
            remaining = (rows.pool_size - j).astype(np.float64)  # |pool \ prefix| (prefix in pool)
            uniform_mass = np.where(greedy < 0, 1.0, epsilon)  # fallback: uniform with prob 1
            is_greedy = (greedy >= 0) & (item == greedy)
            probability = probability * (uniform_mass * allowed / remaining
                                         + (1.0 - epsilon) * is_greedy)
            prefix_probability[:, j] = probability
        return prefix_probability

    def slate_probability(self, slate: np.ndarray) -> np.ndarray:
        """P(slate) (B,): the last prefix probability."""
        return self.prefix_probabilities(slate)[:, -1].copy()

    def position_marginals(self, slate: np.ndarray) -> np.ndarray:
        """P(slate[b, j] at position j) (B, m), marginal over the earlier positions."""
        rows, epsilon = self.rows, self.epsilon
        batch, m = slate.shape
        marginals = np.zeros((batch, m), dtype=np.float64)
        size = rows.pool_size.astype(np.float64)
        states = np.arange(m + 1)[None, :]  # u = number of better candidates already taken
        for j in range(m):
            item = slate[:, j]
            match = rows.ranked == item[:, None]  # (B, k)
            is_candidate = match.any(axis=1)
            # t = greedy rank of the item; for a non-candidate, all valid candidates come first.
            rank = np.where(is_candidate, np.argmax(match, axis=1), rows.num_candidates)
            rank = rank[:, None].astype(np.int64)  # (B, 1)
            cand = is_candidate[:, None]
            alive = np.zeros((batch, m + 1), dtype=np.float64)  # P(item free, u) before i
            alive[:, 0] = 1.0
            for i in range(j):
                remaining = (size - i)[:, None]  # (B, 1)
                below = states < rank  # u < t: greedy takes a better candidate
                at = states == rank  # u == t: greedy would take the item (or fallback)
                better_free = (rank - states).astype(np.float64)
                up = np.where(below, (1.0 - epsilon) + epsilon * better_free / remaining, 0.0)
                stay = np.where(
                    below,
                    epsilon * (remaining - better_free - 1.0) / remaining,
                    np.where(at, np.where(cand, epsilon, 1.0) * (remaining - 1.0) / remaining,
                             0.0),
                )
                moved = np.zeros_like(alive)
                moved[:, 1:] = (alive * up)[:, :-1]
                alive = alive * stay + moved
            remaining = (size - j)[:, None]
            weight = np.where(
                states < rank,
                epsilon / remaining,
                np.where(
                    states == rank,
                    np.where(cand, 1.0 - epsilon + epsilon / remaining, 1.0 / remaining),
                    0.0,
                ),
            )
            marginals[:, j] = (alive * weight).sum(axis=1) * _in_pool(rows, item, self.pool,
                                                                      self.num_items)
        return marginals

    def conditional_expectations(self, values: np.ndarray, slate: np.ndarray) -> np.ndarray:
        """``E[values[a_j] | slate[:, :j]]`` (B, m, V) (see :func:`conditional_expectations`)."""
        rows, epsilon, pool, num_items = self.rows, self.epsilon, self.pool, self.num_items
        values = np.asarray(values, dtype=np.float64)
        if values.ndim != 2 or values.shape[0] != num_items:
            raise UsageError(f"values must have shape (num_items={num_items}, V), got "
                             f"{values.shape}")
        batch, m = slate.shape
        valid = rows.ranked >= 0  # (B, k)
        if pool == "catalog":
            pool_sum = np.broadcast_to(values.sum(axis=0), (batch, values.shape[1])).copy()
        else:
            pool_sum = np.zeros((batch, values.shape[1]))
            for column in range(rows.ranked.shape[1]):
                pool_sum += valid[:, column, None] * values[np.maximum(rows.ranked[:, column], 0)]
        out = np.empty((batch, m, values.shape[1]))
        for j in range(m):
            if j:  # the item at j - 1 is no longer in the pool
                previous = slate[:, j - 1]
                in_pool = _in_pool(rows, previous, pool, num_items)
                pool_sum -= in_pool[:, None] * values[np.clip(previous, 0, num_items - 1)]
            greedy = _greedy(rows, slate[:, :j])
            has_greedy = greedy >= 0
            remaining = (rows.pool_size - j).astype(np.float64)[:, None]
            uniform_mass = np.where(has_greedy, epsilon, 1.0)[:, None]
            greedy_mass = ((1.0 - epsilon) * has_greedy)[:, None]
            out[:, j] = (greedy_mass * values[np.maximum(greedy, 0)]
                         + uniform_mass * pool_sum / np.maximum(remaining, 1.0))
        return out


def sample_slates(candidate_ids: np.ndarray, candidate_scores: np.ndarray, *, m: int,
                  epsilon: float, pool: str = "candidates", num_items: int,
                  rng: np.random.Generator, exclude: ExcludeLike = None) -> SlateSample:
    """Sample ordered slates by epsilon-mixing and return them with exact propensities.

    candidate_ids: (B, k) int64 item ids (duplicates and -1 allowed);
    candidate_scores: (B, k) selection Q of each candidate; ``exclude``: per-row
    ids that may not be shown, either a (B, e) int array padded with -1 or a
    sequence of B id lists. See the module docstring for the exact policy.
    """
    return EpsilonMixing(candidate_ids, candidate_scores, epsilon=epsilon, pool=pool,
                         num_items=num_items, exclude=exclude, m=m).sample(m, rng)


def slate_probability(slate: np.ndarray, candidate_ids: np.ndarray,
                      candidate_scores: np.ndarray, *, epsilon: float,
                      pool: str = "candidates", num_items: int,
                      exclude: ExcludeLike = None) -> np.ndarray:
    """Exact probability (B,) float64 of each given ordered slate (B, m) under epsilon-mixing.

    A slate with a repeated, excluded or out-of-pool item has probability 0.
    """
    policy = EpsilonMixing(candidate_ids, candidate_scores, epsilon=epsilon, pool=pool,
                           num_items=num_items, exclude=exclude)
    return policy.slate_probability(policy.given(slate))


def prefix_probabilities(slate: np.ndarray, candidate_ids: np.ndarray,
                         candidate_scores: np.ndarray, *, epsilon: float,
                         pool: str = "candidates", num_items: int,
                         exclude: ExcludeLike = None) -> np.ndarray:
    """Exact probability (B, m) float64 of each prefix ``slate[b, :j+1]`` under epsilon-mixing.

    The product of the first ``j + 1`` per-position conditionals, so it is non-increasing in
    ``j`` and its last column is :func:`slate_probability` (bit for bit). This is the
    ``pscore_cascade`` column of a decision log.
    """
    policy = EpsilonMixing(candidate_ids, candidate_scores, epsilon=epsilon, pool=pool,
                           num_items=num_items, exclude=exclude)
    return policy.prefix_probabilities(policy.given(slate))


def conditional_expectations(values: np.ndarray, slate: np.ndarray, candidate_ids: np.ndarray,
                             candidate_scores: np.ndarray, *, epsilon: float,
                             pool: str = "candidates", num_items: int) -> np.ndarray:
    """``E[values[a_j] | slate[:, :j]]`` under epsilon-mixing, for every position j: (B, m, V).

    ``values``: (N, V) per catalog item (e.g. representations); the item at j is drawn given
    that the earlier positions hold the given ``slate[:, :j]`` -- greedy with 1 - epsilon, a
    uniform draw from the pool minus the prefix with epsilon, the uniform draw alone where no
    greedy item is left (the fallback). The prefix items are assumed to be in the pool (a
    prefix outside it has probability 0, so what is returned for it does not matter).
    Works in (B, V) pieces: no (B, k, V) array.
    """
    policy = EpsilonMixing(candidate_ids, candidate_scores, epsilon=epsilon, pool=pool,
                           num_items=num_items)
    return policy.conditional_expectations(values, policy.given(slate))


def uniform_prefix_probabilities(num_items: int, m: int, batch: int) -> np.ndarray:
    """P(prefix) of uniformly random slates of m distinct items: ``prod_{l<=j} 1/(N-l)``. (B, m)"""
    steps = 1.0 / (int(num_items) - np.arange(int(m), dtype=np.float64))
    return np.broadcast_to(np.cumprod(steps), (int(batch), int(m))).copy()


def position_marginals(slate: np.ndarray, candidate_ids: np.ndarray,
                       candidate_scores: np.ndarray, *, epsilon: float,
                       pool: str = "candidates", num_items: int,
                       exclude: ExcludeLike = None) -> np.ndarray:
    """Exact marginal probability (B, m) float64 that ``slate[b, j]`` is shown at position j.

    Marginal over everything at earlier positions (see the module docstring for the
    chain used); it does not depend on the other items of the given slate.
    """
    policy = EpsilonMixing(candidate_ids, candidate_scores, epsilon=epsilon, pool=pool,
                           num_items=num_items, exclude=exclude)
    return policy.position_marginals(policy.given(slate))


def greedy_slates(candidate_ids: np.ndarray, candidate_scores: np.ndarray, *, m: int,
                  pool: str = "candidates", num_items: int,
                  exclude: ExcludeLike = None) -> np.ndarray:
    """The epsilon = 0 slate (B, m) int64: top-m unique candidates, then the fallback.

    With the catalog pool and fewer than m valid candidates the remaining positions are
    the fallback uniform draw, so the slate is not deterministic there; this helper then
    fills them with the lowest free item ids (use :func:`sample_slates` for a real draw).
    """
    return EpsilonMixing(candidate_ids, candidate_scores, epsilon=0.0, pool=pool,
                         num_items=num_items, exclude=exclude, m=m).greedy(m)


class _ZeroRng:
    """Stands in for a Generator whose uniform draws are all 0 (lowest free id)."""

    @staticmethod
    def random(size: int) -> np.ndarray:
        return np.zeros(size)
