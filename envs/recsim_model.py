"""RecSim's interest-evolution user model in numpy, vectorised over users.

This module holds the *maths* of ``FlairRec/RecSim-v0``; the gymnasium classes
in ``flair_rec.envs.recsim`` only add spaces, RNG plumbing and episode
book-keeping on top of it, so the single env and the native vector env share
every formula (and every floating-point operation, which is what makes a vector
env of B users bitwise equal to B single envs).

Items
    ``representations`` ``c_a`` (N, D) float32 is what the agent sees; the user
    responds to true ``features`` ``f_a`` (N, F) float32: the catalog's
    ``features`` column if present, else ``g(c_a)`` where ``g`` is the
    action-space *complexity*: ``identity``, ``noisy`` (Gaussian) or
    ``nonlinear`` (a fixed random 2-layer tanh MLP of ``c_a``, re-normalised).

User (Ie et al. 2019, ``recsim/environments/interest_evolution.py``)
    Interest vector ``u`` in [-1, 1]^F, fully observed. A slate of m items is
    scored by ``s_j = score_scale * <u, f_j>``; at most one item is clicked by a
    choice model with a no-click option:

    * ``mnl``: softmax over ``(s_1..s_m, no_click_mass)``;
    * ``proportional``: weights ``max(s_j - min_normalizer, 0)`` and
      ``max(no_click_mass - min_normalizer, 0)`` (RecSim's multinomial
      proportional model);
    * ``cascade``: the user reads the slate in order, clicks position j with
      ``q_j = sigmoid(s_j - no_click_mass)``, and reads on with probability
      ``attention_prob``: ``P(click j) = attention^j q_j prod_{i<j} (1 - q_i)``.

    On a click, RecSim's update: ``alpha = y0 - (y0 / x0) |u|`` (per dimension),
    ``update = alpha * mask * (f - u)`` with ``mask = |f|`` (RecSim uses
    ``mask = f`` for its one-hot features; ``|f|`` is the same there and keeps
    the direction meaningful for dense features). The update is applied towards
    the item with probability ``p = sum((u + 1) / 2 * |f|) / sum(|f|)`` (RecSim's
    ``<(u + 1) / 2, mask>`` for one-hot features) and away from it otherwise;
    ``u`` is clipped to [-1, 1].
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from flair_rec.catalog import nonlinear_item_features
from flair_rec.errors import ConfigError

COMPLEXITIES = ("identity", "noisy", "nonlinear")
CHOICE_MODELS = ("mnl", "proportional", "cascade")
REWARDS = ("click", "watch_time")

# Users scored per chunk in whole-catalog scans: (chunk, N) float32 stays ~16 MB at N = 10^6.
_SCAN_CHUNK_ELEMENTS = 4_000_000


@dataclass(frozen=True)
class RecSimConfig:
    """Settings of the RecSim simulator (the keyword arguments of ``RecSimEnv``)."""

    num_items: int = 10_000
    """Number of generated items (ignored when a catalog is given). Table 1: 10 000 (or 5 000)."""
    dim: int = 30
    """Dimension D of generated representations and features. Table 1: 30 (or 60)."""
    slate_size: int = 1
    """Items per recommendation m; 1 gives ``Discrete(N)`` actions (the paper), m > 1
    ``MultiDiscrete([N] * m)``."""
    complexity: str = "nonlinear"
    """How true features derive from representations when the catalog has no ``features``:
    ``identity`` (f = c), ``noisy`` (f = c + N(0, complexity_noise^2)) or ``nonlinear``
    (a fixed random tanh MLP of c, seeded by item_seed)."""
    complexity_noise: float = 0.3
    """Standard deviation of the Gaussian noise of the ``noisy`` complexity."""
    nonlinear_hidden: int = 64
    """Hidden width of the random MLP of the ``nonlinear`` complexity."""
    item_seed: int = 0
    """Seed of the item set: generated items, the noise / non-linear map and video lengths.
    The item set never depends on the episode seed."""
    num_categories: int = 20
    """Categories of the generated item mixture."""
    num_subcategories: int = 5
    """Sub-categories per category of the generated item mixture."""
    choice_model: str = "mnl"
    """User choice model: ``mnl`` (multinomial logit), ``proportional`` or ``cascade``."""
    score_scale: float = 1.0
    """Multiplier of the affinity ``<u, f>`` before the choice model (calibrated, see
    benchmarks/RESULTS.md)."""
    no_click_mass: float = 4.0
    """Logit (mnl, cascade) or weight (proportional) of not clicking (calibrated)."""
    min_normalizer: float | None = None
    """Offset subtracted from scores by the ``proportional`` model so weights are >= 0;
    None = the lowest reachable score ``-score_scale * max_a ||f_a||_1``."""
    attention_prob: float = 0.9
    """``cascade``: probability of reading on to the next slate position (RecSim: 0.9)."""
    interest_step_x_intercept: float = 1.0
    """RecSim's interest step size ``alpha = y0 - (y0 / x0) |u|``: x0."""
    interest_step_y_intercept: float = 0.3
    """RecSim's interest step size: y0 (the step at u = 0)."""
    freeze_interests: bool = False
    """Keep interests fixed (a contextual bandit: rollouts equal per-decision values)."""
    reward: str = "click"
    """``click`` (1 per click) or ``watch_time`` (minutes watched of the clicked item)."""
    time_budget: float | None = None
    """Minutes a user has per session (None = unlimited): a click spends its watch time, no
    click spends ``step_penalty``; the episode terminates when the budget is spent."""
    step_penalty: float = 1.0
    """Budget spent by a step without a click (RecSim: 1.0)."""
    video_length_mean: float = 4.3
    """Mean of the generated video lengths in minutes (RecSim: 4.3)."""
    video_length_std: float = 1.0
    """Standard deviation of the generated video lengths (RecSim: 1.0)."""

    def __post_init__(self) -> None:
        _check_choice("complexity", self.complexity, COMPLEXITIES)
        _check_choice("choice_model", self.choice_model, CHOICE_MODELS)
        _check_choice("reward", self.reward, REWARDS)
        for name in ("num_items", "dim", "slate_size", "num_categories", "num_subcategories",
                     "nonlinear_hidden"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"RecSim: {name}={getattr(self, name)!r} must be >= 1")
        if not 0.0 <= self.attention_prob <= 1.0:
            raise ConfigError(f"RecSim: attention_prob={self.attention_prob!r} must be in [0, 1]")
        if self.complexity_noise < 0:
            raise ConfigError(f"RecSim: complexity_noise={self.complexity_noise!r} must be >= 0")
        if self.time_budget is not None and self.time_budget <= 0:
            raise ConfigError(f"RecSim: time_budget={self.time_budget!r} must be > 0 or None")
        if self.interest_step_x_intercept <= 0:
            raise ConfigError("RecSim: interest_step_x_intercept must be > 0")

    @classmethod
    def from_kwargs(cls, kwargs: dict[str, Any]) -> RecSimConfig:
        """Build from keyword arguments; unknown names are a ``ConfigError`` naming them."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(kwargs) - known)
        if unknown:
            raise ConfigError(f"RecSim: unknown option(s) {', '.join(unknown)}; "
                              f"known: {', '.join(sorted(known))}")
        return cls(**kwargs)


def _check_choice(name: str, value: str, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise ConfigError(f"RecSim: {name}={value!r} is not one of {', '.join(allowed)}")


def generate_representations(num_items: int, dim: int, *, seed: int, num_categories: int = 20,
                             num_subcategories: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """Items from a category / sub-category Gaussian mixture in [-1, 1]^D.

    Returns ``(representations (N, D) float32, subcategory (N,) int64)`` where
    ``subcategory // num_subcategories`` is the category.
    """
    rng = np.random.default_rng(seed)
    category_centres = rng.uniform(-0.6, 0.6, size=(num_categories, dim))
    sub_centres = (category_centres[:, None, :]
                   + rng.normal(0.0, 0.2, size=(num_categories, num_subcategories, dim)))
    sub_centres = sub_centres.reshape(num_categories * num_subcategories, dim)
    subcategory = rng.integers(0, len(sub_centres), size=num_items)
    items = sub_centres[subcategory] + rng.normal(0.0, 0.1, size=(num_items, dim))
    return np.clip(items, -1.0, 1.0).astype(np.float32), subcategory.astype(np.int64)


def derive_features(representations: np.ndarray, complexity: str, *, seed: int,
                    noise: float = 0.3, hidden: int = 64) -> np.ndarray:
    """True features ``f = g(c)`` (N, F = D) float32 for the given complexity.

    ``nonlinear`` is a fixed function of ``c`` (so ``Q(s, c)`` can learn it):
    standardise ``c`` with the catalog's statistics, a random 2-layer tanh MLP,
    then per-dimension standardisation and ``tanh(0.8 z)`` to land in (-1, 1).
    """
    c = np.asarray(representations, dtype=np.float64)  # (N, D)
    rng = np.random.default_rng([seed, 7919])  # independent of the item-generation stream
    if complexity == "identity":
        return c.astype(np.float32)
    if complexity == "noisy":
        return (c + rng.normal(0.0, noise, size=c.shape)).astype(np.float32)
    if complexity != "nonlinear":
        raise ConfigError(f"RecSim: complexity={complexity!r} is not one of "
                          f"{', '.join(COMPLEXITIES)}")
    return nonlinear_item_features(c, seed=seed, hidden=hidden)


@dataclass
class StepResult:
    """What one user-model step returns for B users (arrays over users)."""

    states: np.ndarray           # (B, F) float32 next interests
    budgets: np.ndarray          # (B,) float64 remaining time (inf when unlimited)
    click_position: np.ndarray   # (B,) int64, -1 = no click
    clicks: np.ndarray           # (B, m) int8
    click_probabilities: np.ndarray  # (B, m) float64
    no_click_probability: np.ndarray  # (B,) float64
    watch_time: np.ndarray       # (B,) float64
    reward: np.ndarray           # (B,) float64
    terminated: np.ndarray       # (B,) bool (time budget spent)


class RecSimModel:
    """Items + user model; every method is vectorised over a batch of users.

    Built once per env from the config and (optionally) an ``ItemCatalog``;
    holds only numpy arrays so envs pickle cheaply.
    """

    def __init__(self, config: RecSimConfig, catalog: Any = None) -> None:
        self.config = config
        lengths = None
        if catalog is not None:
            self.representations = np.ascontiguousarray(catalog.representations,
                                                        dtype=np.float32)
            self.item_ids = np.asarray(catalog.item_ids, dtype=np.int64)
            self.catalog_sha256: str | None = getattr(catalog, "sha256", None)
            features = getattr(catalog, "features", None)
            metadata = getattr(catalog, "metadata", None)
            if metadata is not None and "video_length" in metadata.column_names:
                lengths = np.asarray(metadata.column("video_length").to_numpy(
                    zero_copy_only=False), dtype=np.float64)
        else:
            self.representations, _ = generate_representations(
                config.num_items, config.dim, seed=config.item_seed,
                num_categories=config.num_categories,
                num_subcategories=config.num_subcategories)
            self.item_ids = np.arange(config.num_items, dtype=np.int64)
            self.catalog_sha256 = None
            features = None
        if features is None:
            features = derive_features(self.representations, config.complexity,
                                       seed=config.item_seed, noise=config.complexity_noise,
                                       hidden=config.nonlinear_hidden)
            self.features_source = config.complexity
        else:
            self.features_source = "catalog"
        self.features = np.ascontiguousarray(features, dtype=np.float32)  # (N, F)
        if len(self.features) != len(self.representations):
            raise ConfigError(f"RecSim: catalog has {len(self.representations)} items but "
                              f"{len(self.features)} feature rows")
        if lengths is None:
            rng = np.random.default_rng([config.item_seed, 104729])
            lengths = rng.normal(config.video_length_mean, config.video_length_std,
                                 size=len(self.features))
        # RecSim caps at 100 minutes; a floor keeps watch time positive.
        self.video_lengths = np.clip(lengths, 0.1, 100.0).astype(np.float64)  # (N,)
        if config.min_normalizer is None:
            lowest = np.abs(self.features.astype(np.float64)).sum(axis=1).max()
            self.min_normalizer = -config.score_scale * float(lowest)
        else:
            self.min_normalizer = float(config.min_normalizer)

    # ------------------------------------------------------------------ sizes
    @property
    def num_items(self) -> int:
        return int(self.features.shape[0])

    @property
    def feature_dim(self) -> int:
        return int(self.features.shape[1])

    @property
    def representation_dim(self) -> int:
        return int(self.representations.shape[1])

    # ------------------------------------------------------------------ users
    def initial_interests(self, rng: np.random.Generator) -> np.ndarray:
        """One user's interests (F,) float32, uniform in [-1, 1] as RecSim's sampler."""
        return rng.uniform(-1.0, 1.0, size=self.feature_dim).astype(np.float32)

    def initial_budget(self) -> float:
        return float("inf") if self.config.time_budget is None else float(self.config.time_budget)

    # ------------------------------------------------------------------ choice
    def scores(self, states: np.ndarray, slates: np.ndarray) -> np.ndarray:
        """Scaled affinities ``score_scale * <u, f_j>`` (B, m) float64.

        Elementwise product + sum over the last axis (not BLAS), so a row's value
        does not depend on how many users share the call.
        """
        features = self.features[slates].astype(np.float64)  # (B, m, F)
        u = np.asarray(states, dtype=np.float64)[:, None, :]  # (B, 1, F)
        return self.config.score_scale * (features * u).sum(axis=-1)

    def choice_from_scores(self, scores: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Click probabilities per position (B, m) and of no click (B,) for scores (B, m)."""
        cfg = self.config
        if cfg.choice_model == "mnl":
            top = np.maximum(scores.max(axis=1), cfg.no_click_mass)  # (B,) for stability
            weights = np.exp(scores - top[:, None])
            none = np.exp(cfg.no_click_mass - top)
        elif cfg.choice_model == "proportional":
            weights = np.maximum(scores - self.min_normalizer, 0.0)
            none = np.full(len(scores), max(cfg.no_click_mass - self.min_normalizer, 0.0))
        else:  # cascade
            q = 1.0 / (1.0 + np.exp(cfg.no_click_mass - scores))  # (B, m)
            m = scores.shape[1]
            reach = np.ones_like(q)  # P(user reads position j and has not clicked before)
            if m > 1:
                reach[:, 1:] = np.cumprod(cfg.attention_prob * (1.0 - q[:, :-1]), axis=1)
            probs = reach * q
            return probs, np.clip(1.0 - probs.sum(axis=1), 0.0, 1.0)
        total = weights.sum(axis=1) + none
        safe = np.where(total > 0, total, 1.0)
        probs = np.where(total[:, None] > 0, weights / safe[:, None], 0.0)
        return probs, np.where(total > 0, none / safe, 1.0)

    def choice_probabilities(self, states: np.ndarray,
                             slates: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(P(click j) (B, m), P(no click) (B,))`` for states (B, F) and slates (B, m)."""
        return self.choice_from_scores(self.scores(states, slates))

    def expected_reward(self, states: np.ndarray, slates: np.ndarray,
                        budgets: np.ndarray | None = None) -> np.ndarray:
        """Exact expected reward (B,) of slates (B, m) for users in states (B, F).

        Clicks: ``sum_j P(click j)``. Watch time: ``sum_j P(click j) min(budget, len_j)``
        (``budgets`` None = unlimited).
        """
        states = np.asarray(states, dtype=np.float32)
        slates = _as_slates(slates)
        probs, _ = self.choice_probabilities(states, slates)
        if self.config.reward == "click":
            return probs.sum(axis=1)
        watch = self.video_lengths[slates]  # (B, m)
        if budgets is not None:
            watch = np.minimum(watch, np.asarray(budgets, dtype=np.float64)[:, None])
        return (probs * watch).sum(axis=1)

    # ------------------------------------------------------------------ dynamics
    def step(self, states: np.ndarray, budgets: np.ndarray, slates: np.ndarray,
             uniforms: np.ndarray) -> StepResult:
        """Advance B users by one recommendation.

        ``uniforms`` (B, 2) in [0, 1): column 0 samples the click, column 1 the
        direction of the interest update -- the only randomness, drawn by the
        caller from each user's own generator.
        """
        cfg = self.config
        states = np.asarray(states, dtype=np.float32)
        slates = _as_slates(slates)
        batch, m = slates.shape
        probs, no_click = self.choice_probabilities(states, slates)
        # Click position: first j with cumsum(p)_j > r; r beyond the total = no click.
        position = (np.cumsum(probs, axis=1) <= uniforms[:, :1]).sum(axis=1)  # (B,) in 0..m
        clicked = position < m
        click_position = np.where(clicked, position, -1).astype(np.int64)
        clicks = np.zeros((batch, m), dtype=np.int8)
        rows = np.flatnonzero(clicked)
        clicks[rows, position[rows]] = 1
        items = slates[rows, position[rows]]  # (C,) clicked items

        budgets = np.asarray(budgets, dtype=np.float64).copy()
        watch_time = np.zeros(batch, dtype=np.float64)
        watch_time[rows] = np.minimum(self.video_lengths[items], budgets[rows])
        budgets = budgets - np.where(clicked, watch_time, cfg.step_penalty)
        terminated = budgets <= 0.0

        next_states = states.copy()
        if not cfg.freeze_interests and len(rows):
            next_states[rows] = self.update_interests(states[rows], items, uniforms[rows, 1])
        reward = clicked.astype(np.float64) if cfg.reward == "click" else watch_time
        return StepResult(next_states, budgets, click_position, clicks, probs, no_click,
                          watch_time, reward, terminated)

    def update_interests(self, states: np.ndarray, items: np.ndarray,
                         uniforms: np.ndarray) -> np.ndarray:
        """RecSim's interest-evolution update for users (C, F) who clicked ``items`` (C,)."""
        cfg = self.config
        u = np.asarray(states, dtype=np.float64)
        f = self.features[items].astype(np.float64)  # (C, F)
        y0, x0 = cfg.interest_step_y_intercept, cfg.interest_step_x_intercept
        alpha = y0 - (y0 / x0) * np.abs(u)
        mask = np.abs(f)
        update = alpha * mask * (f - u)
        mass = mask.sum(axis=1)
        towards = np.clip(((u + 1.0) / 2.0 * mask).sum(axis=1) / np.where(mass > 0, mass, 1.0),
                          0.0, 1.0)
        sign = np.where(uniforms < towards, 1.0, -1.0)[:, None]
        return np.clip(u + sign * update, -1.0, 1.0).astype(np.float32)

    # ------------------------------------------------------------------ references
    def item_values(self, states: np.ndarray) -> np.ndarray:
        """Expected reward of every single item (B, N) float32 for states (B, F)."""
        return self._values_of_scores(self._catalog_scores(states))

    def _catalog_scores(self, states: np.ndarray) -> np.ndarray:
        """``score_scale * <u, f_j>`` of every item (B, N) float32 (one BLAS product)."""
        states = np.asarray(states, dtype=np.float32)
        return self.config.score_scale * (states @ self.features.T)

    def _values_of_scores(self, s: np.ndarray, items: np.ndarray | None = None) -> np.ndarray:
        """Single-item expected rewards (b, n) float32 of scores ``s (b, n)`` of ``items
        (b, n)`` (None: every item of the catalog, n = N)."""
        probs, _ = self.choice_from_scores(s.reshape(-1, 1).astype(np.float64))
        values = probs.reshape(s.shape)
        if self.config.reward == "watch_time":
            values = values * (self.video_lengths[None, :] if items is None
                               else self.video_lengths[items])
        return values.astype(np.float32)

    def best_items(self, states: np.ndarray, m: int = 1) -> np.ndarray:
        """The m items of highest single-item expected reward, best first: (B, m) positions.

        Scans the whole catalog in user chunks. For clicks with mnl / proportional /
        cascade this top-m slate is the best slate (the click probability rises in
        every item's score; cascade prefers the best first).
        """
        states = np.atleast_2d(np.asarray(states, dtype=np.float32))
        out = np.empty((len(states), m), dtype=np.int64)
        chunk = max(1, _SCAN_CHUNK_ELEMENTS // max(self.num_items, 1))
        for start in range(0, len(states), chunk):
            if m == 1 and self._value_rises_with_score():
                out[start:start + chunk, 0] = self._best_by_score(
                    self._catalog_scores(states[start:start + chunk]))
            else:
                values = self.item_values(states[start:start + chunk])  # (b, N)
                out[start:start + chunk] = _top_m(values, m)
        return out

    def _value_rises_with_score(self) -> bool:
        """Whether an item's single-item expected reward is a non-decreasing function of its
        score alone (clicks; mnl / cascade: a logistic of the score; not watch time, whose
        lengths differ per item, nor proportional, flat at 0 below its normaliser)."""
        return self.config.reward == "click" and self.config.choice_model in ("mnl", "cascade")

    def _best_by_score(self, s: np.ndarray, pool: int = 64) -> np.ndarray:
        """``item_values(...).argmax(axis=1)`` from the scores ``s (b, N)``, exactly (the
        first index of the largest float32 value), valuing only each row's ``pool``
        highest-scored items: the value rises with the score, so an item outside them can
        tie the best value only if the pool's lowest does too -- then the row is valued
        whole."""
        b, n = s.shape
        if n <= pool:
            return self._values_of_scores(s).argmax(axis=1)
        rows = np.arange(b)[:, None]
        top = np.argpartition(-s, pool - 1, axis=1)[:, :pool]  # (b, pool) highest scores
        values = self._values_of_scores(s[rows, top], top)  # (b, pool)
        best = values.max(axis=1)
        lowest = values[rows[:, 0], s[rows, top].argmin(axis=1)]
        out = np.where(values == best[:, None], top, n).min(axis=1)  # first index of the best
        for row in np.flatnonzero(lowest >= best):  # saturated: the pool may not hold them all
            out[row] = self._values_of_scores(s[row:row + 1]).argmax(axis=1)[0]
        return out

    def nearest_items(self, states: np.ndarray, m: int = 1) -> np.ndarray:
        """The naive heuristic: items whose *representation* is nearest (L2) the interests.

        (B, m) positions; needs representation dim == feature dim.
        """
        if self.representation_dim != self.feature_dim:
            raise ConfigError(f"RecSim: nearest-representation heuristic needs representation "
                              f"dim {self.representation_dim} == feature dim {self.feature_dim}")
        states = np.atleast_2d(np.asarray(states, dtype=np.float32))
        norms = (self.representations.astype(np.float32) ** 2).sum(axis=1)  # (N,)
        out = np.empty((len(states), m), dtype=np.int64)
        chunk = max(1, _SCAN_CHUNK_ELEMENTS // max(self.num_items, 1))
        for start in range(0, len(states), chunk):
            # -||c - u||^2 up to a per-user constant
            closeness = 2.0 * states[start:start + chunk] @ self.representations.T - norms
            out[start:start + chunk] = _top_m(closeness, m)
        return out


def _top_m(values: np.ndarray, m: int) -> np.ndarray:
    """Indices of the m largest values per row, largest first: (B, m)."""
    if m == 1:
        return values.argmax(axis=1)[:, None]
    part = np.argpartition(-values, m - 1, axis=1)[:, :m]
    order = np.argsort(-np.take_along_axis(values, part, axis=1), axis=1, kind="stable")
    return np.take_along_axis(part, order, axis=1)


def _as_slates(slates: np.ndarray) -> np.ndarray:
    slates = np.asarray(slates, dtype=np.int64)
    return slates[:, None] if slates.ndim == 1 else slates
