"""``FlairRec/RecSim-v0``: RecSim's interest-evolution recommender as gymnasium envs.

``RecSimEnv`` is one user; ``RecSimVectorEnv`` steps B users in one numpy call
(registered as the id's ``vector_entry_point``) and is bitwise equal to B
``RecSimEnv`` seeded ``seed, seed + 1, ...`` with next-step autoreset. The
maths lives in ``flair_rec.envs.recsim_model``; both classes draw all their
randomness from one ``numpy.random.Generator`` per user (``self.np_random``
for the single env), in the same order: ``uniform(-1, 1, F)`` at reset, then
``random(2)`` per step (click, direction of the interest update).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from flair_rec.envs.capabilities import EnvCapabilities, Reference
from flair_rec.envs.recsim_model import RecSimConfig, RecSimModel, StepResult
from flair_rec.errors import ConfigError, UsageError

__all__ = ["RecSimEnv", "RecSimVectorEnv", "RecSimConfig", "RecSimModel", "load_catalog"]


def load_catalog(catalog: Any = None, catalog_path: str | None = None,
                 normalization: str = "minmax") -> Any:
    """The ``ItemCatalog`` to simulate over: the object, a Parquet path, or None (generated)."""
    if catalog_path in ("", None):
        return catalog
    if catalog is not None:
        raise ConfigError("RecSim: give either catalog= or catalog_path=, not both")
    from flair_rec.catalog import ItemCatalog  # envs depend on flair_rec.catalog only

    return ItemCatalog.read(catalog_path, normalization=normalization)


class _RecSimApi(EnvCapabilities):
    """Reference-policy helpers shared by the single and the vector env; its capabilities
    (``flair_rec.envs.capabilities``): the best-item reference and every item's value."""

    model: RecSimModel
    kwargs_config = RecSimConfig
    """The dataclass whose fields are the further keyword arguments (``**kwargs``)."""

    @property
    def action_representations(self) -> np.ndarray:
        """What the agent retrieves over: (N, D) float32 (``catalog.representations``)."""
        return self.model.representations

    @property
    def item_ids(self) -> np.ndarray:
        """User-facing item id of each action position: (N,) int64."""
        return self.model.item_ids

    @property
    def true_features(self) -> np.ndarray:
        """The features the simulated user responds to: (N, F) float32."""
        return self.model.features

    def expected_reward(self, states: np.ndarray, slates: np.ndarray) -> np.ndarray:
        """Exact expected reward (B,) of slates (B, m) (or (B,) items) for states (B, F)."""
        return self.model.expected_reward(np.atleast_2d(states), slates)

    def best_item(self, states: np.ndarray) -> np.ndarray:
        """Position of the single item of highest expected reward per state: (B,) int64."""
        return self.model.best_items(states, 1)[:, 0]

    def best_item_reference(self, states: np.ndarray) -> np.ndarray:
        """The reference slate (B, m): the m items of highest expected reward, best first."""
        return self.model.best_items(states, self.model.config.slate_size)

    def reference(self) -> Reference:
        """The best-item policy (``best_item_reference``): what a run is measured against."""
        def best(obs: np.ndarray) -> np.ndarray:
            return np.asarray(self.best_item_reference(obs), dtype=np.int64).reshape(len(obs), -1)

        return Reference("best-item", policy=best)

    def item_values(self):  # noqa: ANN201 - states (B, S) -> (B, N)
        """Every item's expected reward for states (B, S): ``RecSimModel.item_values``."""
        return self.model.item_values

    def nearest_item_heuristic(self, states: np.ndarray) -> np.ndarray:
        """Naive slate (B, m): items whose representation is nearest the interest vector."""
        return self.model.nearest_items(states, self.model.config.slate_size)

    def to_actions(self, slates: np.ndarray) -> np.ndarray:
        """Slates (B, m) to this env's action format: (B,) for m = 1, else (B, m)."""
        slates = np.asarray(slates, dtype=np.int64)
        return slates[:, 0] if self.model.config.slate_size == 1 else slates


def _spaces(model: RecSimModel) -> tuple[spaces.Box, spaces.Space]:
    observation_space = spaces.Box(-1.0, 1.0, shape=(model.feature_dim,), dtype=np.float32)
    m = model.config.slate_size
    if m == 1:
        action_space: spaces.Space = spaces.Discrete(model.num_items)
    else:
        action_space = spaces.MultiDiscrete(np.full(m, model.num_items, dtype=np.int64))
    return observation_space, action_space


def _check_slates(slates: np.ndarray, num_items: int) -> None:
    if slates.size and (slates.min() < 0 or slates.max() >= num_items):
        bad = slates[(slates < 0) | (slates >= num_items)].ravel()[0]
        raise UsageError(f"RecSim: action {int(bad)} is outside 0..{num_items - 1}")


class RecSimEnv(_RecSimApi, gym.Env):
    """RecSim interest evolution (Ie et al. 2019) over a large item set.

    ## Description
    A user with interest vector ``u`` is recommended a slate of m items per step
    and clicks at most one by a choice model over the affinities
    ``score_scale * <u, f_a>`` of the items' *true* features. Clicks move the
    user's interests towards (or away from) the clicked item, so the best
    recommendation changes within an episode. The agent sees the items'
    representations ``c_a`` only; with ``complexity`` "noisy" / "nonlinear" the
    features are a noisy / non-linear function of them, so "nearest
    representation" is not "best item". See ``flair_rec.envs.recsim_model``.

    ## Action Space
    ``Discrete(N)`` (slate_size 1) or ``MultiDiscrete([N] * m)``: catalog row positions.

    ## Observation Space
    ``Box(-1, 1, (F,), float32)``: the user's interests (fully observed).

    ## Rewards
    1 per click (``reward="click"``) or the watch time of the clicked item
    (``reward="watch_time"``). ``info``: ``clicks`` (m,) int8, ``click_position``
    (-1 = none), ``click_probabilities`` (m,), ``no_click_probability``,
    ``reward_click``, ``reward_watch_time``, ``time_budget``.

    ## Episode End
    Truncated after 20 steps (registration ``max_episode_steps``); terminated when
    a ``time_budget`` is set and spent.

    ## Arguments
    ``catalog`` (an ``ItemCatalog``) or ``catalog_path`` (Parquet, read with
    ``normalization``), else a generated item set; every other keyword is a
    ``RecSimConfig`` field (num_items, dim, slate_size, complexity, choice_model,
    score_scale, no_click_mass, freeze_interests, reward, time_budget, ...).
    ``reset(options={"interests": u})`` starts from given interests (F,).
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, *, catalog: Any = None, catalog_path: str | None = None,
                 normalization: str = "minmax", render_mode: str | None = None,
                 **kwargs: Any) -> None:
        if render_mode is not None:
            raise ConfigError(f"RecSim: render_mode={render_mode!r} is not supported")
        self.render_mode = None
        self.config = RecSimConfig.from_kwargs(kwargs)
        self.model = RecSimModel(self.config, load_catalog(catalog, catalog_path, normalization))
        self.observation_space, self.action_space = _spaces(self.model)
        self._interests = np.zeros(self.model.feature_dim, dtype=np.float32)  # (F,)
        self._budget = self.model.initial_budget()

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        interests = self.model.initial_interests(self.np_random)  # always drawn: RNG order
        if options and options.get("interests") is not None:
            interests = _interests_option(options["interests"], self.model.feature_dim)
        self._interests = interests
        self._budget = self.model.initial_budget()
        return self._interests.copy(), {"time_budget": self._budget}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        slate = np.asarray(action, dtype=np.int64).reshape(1, -1)  # (1, m)
        if slate.shape[1] != self.config.slate_size:
            raise UsageError(f"RecSim: action has {slate.shape[1]} items, "
                             f"expected slate_size={self.config.slate_size}")
        _check_slates(slate, self.model.num_items)
        uniforms = self.np_random.random(2)[None, :]  # (1, 2)
        result = self.model.step(self._interests[None, :], np.array([self._budget]), slate,
                                 uniforms)
        self._interests = result.states[0]
        self._budget = float(result.budgets[0])
        info = {key: value[0] for key, value in _step_info(result).items()}
        info["click_position"] = int(info["click_position"])
        return (self._interests.copy(), float(result.reward[0]), bool(result.terminated[0]),
                False, info)


def _generator(state: dict[str, Any]) -> np.random.Generator:
    """A numpy Generator in the ``bit_generator.state`` ``state``."""
    kinds = {"PCG64": np.random.PCG64, "PCG64DXSM": np.random.PCG64DXSM,
             "MT19937": np.random.MT19937, "Philox": np.random.Philox, "SFC64": np.random.SFC64}
    kind = state.get("bit_generator")
    if kind not in kinds:
        raise ConfigError(f"RecSim state: unknown bit generator {kind!r}")
    bit_generator = kinds[kind]()
    bit_generator.state = state
    return np.random.Generator(bit_generator)


def _interests_option(value: Any, dim: int, batch: int | None = None) -> np.ndarray:
    interests = np.asarray(value, dtype=np.float32)
    shape = (dim,) if batch is None else (batch, dim)
    if interests.shape != shape or not np.all(np.isfinite(interests)):
        raise UsageError(f"RecSim: reset option 'interests' must be finite with shape {shape}, "
                         f"got {interests.shape}")
    return np.clip(interests, -1.0, 1.0)


def _step_info(result: StepResult) -> dict[str, np.ndarray]:
    return {
        "clicks": result.clicks,                              # (B, m) int8
        "click_position": result.click_position,              # (B,) int64
        "click_probabilities": result.click_probabilities,    # (B, m)
        "no_click_probability": result.no_click_probability,  # (B,)
        "reward_click": (result.click_position >= 0).astype(np.float64),
        "reward_watch_time": result.watch_time,
        "time_budget": result.budgets,
    }


class RecSimVectorEnv(_RecSimApi, VectorEnv):
    """B RecSim users stepped in one numpy call, with next-step autoreset.

    Sub-env i is user i with its own generator (``reset(seed=s)`` seeds user i
    with ``s + i``, like gymnasium's vector envs) and equals a ``RecSimEnv``
    seeded the same, wrapped in a ``TimeLimit(max_episode_steps)``. Per step the
    work is O(B * m * F) plus one generator call per user.

    ``info`` holds arrays over users with gymnasium's ``_key`` masks (False for
    users being auto-reset at this step). ``reset(options=...)`` accepts
    ``interests`` (B, F) and ``reset_mask`` (B,) bool.
    """

    metadata: dict[str, Any] = {"render_modes": [], "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int = 16, *, max_episode_steps: int | None = 20,
                 catalog: Any = None, catalog_path: str | None = None,
                 normalization: str = "minmax", render_mode: str | None = None,
                 **kwargs: Any) -> None:
        if num_envs < 1:
            raise ConfigError(f"RecSim: num_envs={num_envs} must be >= 1")
        if render_mode is not None:
            raise ConfigError(f"RecSim: render_mode={render_mode!r} is not supported")
        self.render_mode = None
        self.num_envs = int(num_envs)
        self.max_episode_steps = max_episode_steps
        self.config = RecSimConfig.from_kwargs(kwargs)
        self.model = RecSimModel(self.config, load_catalog(catalog, catalog_path, normalization))
        self.single_observation_space, self.single_action_space = _spaces(self.model)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        dim = self.model.feature_dim
        self._interests = np.zeros((self.num_envs, dim), dtype=np.float32)  # (B, F)
        self._budgets = np.full(self.num_envs, self.model.initial_budget())  # (B,)
        self._elapsed = np.zeros(self.num_envs, dtype=np.int64)              # (B,)
        self._autoreset = np.zeros(self.num_envs, dtype=bool)                # (B,)
        self._user_rngs: list[np.random.Generator] | None = None
        self._uniforms = np.zeros((self.num_envs, 2), dtype=np.float64)      # (B, 2)

    def get_attr(self, name: str) -> tuple[Any, ...]:
        """Attribute of every sub-env (they share one item set), as SyncVectorEnv."""
        return tuple(getattr(self, name) for _ in range(self.num_envs))

    def state_dict(self) -> dict[str, Any]:
        """The users' mutable state as arrays and generator states (no pickle needed).

        With :meth:`load_state_dict` on an env built with the same arguments, the
        copy continues exactly where this one is (checkpoints of a training run).
        """
        return {
            "interests": self._interests.copy(),
            "budgets": self._budgets.copy(),
            "elapsed": self._elapsed.copy(),
            "autoreset": self._autoreset.copy(),
            "uniforms": self._uniforms.copy(),
            "user_rngs": (None if self._user_rngs is None
                          else [rng.bit_generator.state for rng in self._user_rngs]),
            "np_random": None if self._np_random is None else self._np_random.bit_generator.state,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` (same ``num_envs`` and item set)."""
        arrays = {"interests": self._interests, "budgets": self._budgets,
                  "elapsed": self._elapsed, "autoreset": self._autoreset,
                  "uniforms": self._uniforms}
        for name, target in arrays.items():
            value = np.asarray(state[name])
            if value.shape != target.shape:
                raise ConfigError(f"RecSim state: {name!r} has shape {value.shape}, this env "
                                  f"has {target.shape}")
            target[...] = value
        if state["user_rngs"] is None:
            self._user_rngs = None
        else:
            if len(state["user_rngs"]) != self.num_envs:
                raise ConfigError(f"RecSim state: {len(state['user_rngs'])} users, this env "
                                  f"has {self.num_envs}")
            self._user_rngs = [_generator(rng_state) for rng_state in state["user_rngs"]]
        if state["np_random"] is not None:
            self.np_random = _generator(state["np_random"])

    def _reset_user(self, i: int) -> None:
        assert self._user_rngs is not None
        self._interests[i] = self.model.initial_interests(self._user_rngs[i])
        self._budgets[i] = self.model.initial_budget()
        self._elapsed[i] = 0

    def reset(self, *, seed: int | list[int | None] | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        options = options or {}
        mask = options.get("reset_mask")
        mask = (np.ones(self.num_envs, dtype=bool) if mask is None
                else np.asarray(mask, dtype=bool).reshape(self.num_envs))
        if isinstance(seed, int | np.integer):
            super().reset(seed=int(seed))
            seeds: list[int | None] = [int(seed) + i for i in range(self.num_envs)]
        elif seed is None:
            seeds = [None] * self.num_envs
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise UsageError(f"RecSim: {len(seeds)} seeds for {self.num_envs} envs")
        if self._user_rngs is None:
            self._user_rngs = [seeding.np_random(s)[0] for s in seeds]
        else:
            for i in np.flatnonzero(mask):
                if seeds[i] is not None:
                    self._user_rngs[i] = seeding.np_random(seeds[i])[0]
        for i in np.flatnonzero(mask):
            self._reset_user(int(i))
        if options.get("interests") is not None:
            interests = _interests_option(options["interests"], self.model.feature_dim,
                                          self.num_envs)
            self._interests[mask] = interests[mask]
        self._autoreset[mask] = False
        info = {"time_budget": self._budgets.copy(), "_time_budget": mask.copy()}
        return self._interests.copy(), info

    def step(self, actions: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                          dict[str, Any]]:
        if self._user_rngs is None:
            raise UsageError("RecSim: call reset() before step()")
        m = self.config.slate_size
        slates = np.asarray(actions, dtype=np.int64).reshape(self.num_envs, -1)  # (B, m)
        if slates.shape[1] != m:
            raise UsageError(f"RecSim: actions have {slates.shape[1]} items per env, "
                             f"expected slate_size={m}")
        resetting = self._autoreset.copy()
        active = np.flatnonzero(~resetting)
        for i in np.flatnonzero(resetting):
            self._reset_user(int(i))
        for i in active:
            self._user_rngs[i].random(out=self._uniforms[i])
        _check_slates(slates[active], self.model.num_items)

        rewards = np.zeros(self.num_envs, dtype=np.float64)
        terminated = np.zeros(self.num_envs, dtype=bool)
        truncated = np.zeros(self.num_envs, dtype=bool)
        info: dict[str, Any] = {
            "clicks": np.zeros((self.num_envs, m), dtype=np.int8),
            "click_position": np.full(self.num_envs, -1, dtype=np.int64),
            "click_probabilities": np.zeros((self.num_envs, m), dtype=np.float64),
            "no_click_probability": np.zeros(self.num_envs, dtype=np.float64),
            "reward_click": np.zeros(self.num_envs, dtype=np.float64),
            "reward_watch_time": np.zeros(self.num_envs, dtype=np.float64),
        }
        if len(active) == self.num_envs:
            result = self.model.step(self._interests, self._budgets, slates, self._uniforms)
            self._interests[:] = result.states
            self._budgets[:] = result.budgets
            rewards[:] = result.reward
            terminated[:] = result.terminated
            for key, value in _step_info(result).items():
                if key in info:
                    info[key][:] = value
        elif len(active):
            result = self.model.step(self._interests[active], self._budgets[active],
                                     slates[active], self._uniforms[active])
            self._interests[active] = result.states
            self._budgets[active] = result.budgets
            rewards[active] = result.reward
            terminated[active] = result.terminated
            for key, value in _step_info(result).items():
                if key in info:
                    info[key][active] = value
        self._elapsed[active] += 1
        if self.max_episode_steps is not None:
            truncated[active] = self._elapsed[active] >= self.max_episode_steps
        self._autoreset = terminated | truncated
        info["time_budget"] = self._budgets.copy()
        stepped = ~resetting
        for key in list(info):
            info[f"_{key}"] = stepped
        info["_time_budget"] = np.ones(self.num_envs, dtype=bool)
        return self._interests.copy(), rewards, terminated, truncated, info
