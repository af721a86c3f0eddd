"""``flair-rec collect``: roll a policy out in RecSim and write an OPE-grade decision log.

The policy (a bundle through :class:`flair_rec.serving.Recommender`, a run's checkpoint,
or any :class:`~flair_rec.evaluation.targets.TargetPolicy`) retrieves and scores its
candidates deterministically; exploration is epsilon-mixing only (no query noise), so
every logged slate carries its exact propensities (:func:`flair_rec.propensity.sample_slates`).
Users are stepped ``num_envs`` at a time in RecSim's native vector env through the shared
:func:`flair_rec.training.rollout.rollout` (``queue=True``: a slot whose episode ended takes
the next one; ``spend_autoreset=True``: it is auto-reset by the env at its next step, which
is not logged), and every row is built by :func:`flair_rec.logs.decision_rows`.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from flair_rec.errors import UsageError
from flair_rec.evaluation.targets import TargetPolicy
from flair_rec.logs import DecisionLogWriter, decision_rows, list_parts
from flair_rec.propensity import POOLS, sample_slates
from flair_rec.training.rollout import RolloutStep, rollout, step_clicks
from flair_rec.utils import atomic_write_json

ENVS = ("recsim",)
SUMMARY_FILE = "_collect.json"


@dataclass(frozen=True)
class CollectConfig:
    """Settings of one collection rollout."""

    env: str = "recsim"
    """Simulator (only ``recsim``)."""
    catalog: str | None = None
    """items.parquet the simulator's items come from (None: the env's generated items)."""
    episodes: int = 100
    """Episodes (users) to roll out."""
    epsilon: float = 0.1
    """epsilon-mixing exploration of the logging policy (per slate position)."""
    pool: str = "catalog"
    """Where exploration draws from: ``catalog`` (every item) or ``candidates``."""
    m: int = 1
    """Slate size."""
    freeze_interests: bool = False
    """Freeze user interests (a contextual bandit: on-policy value = per-decision truth)."""
    seed: int = 0
    """Seed of the users and of the exploration draws."""
    num_envs: int = 64
    """Users stepped together (the policy runs on this batch)."""
    rows_per_part: int = 100_000
    """Decisions per Parquet part file."""
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    """Further RecSim keyword arguments (e.g. ``choice_model``)."""
    catalog_options: dict[str, Any] = field(default_factory=dict)
    """How ``catalog`` is read: ``id_col``, ``embedding_cols`` (``ItemCatalog.read``)."""


@dataclass
class CollectSummary:
    """What a collection wrote."""

    out: str
    decisions: int
    episodes: int
    mean_reward: float
    """The logging (epsilon-mixed) policy's on-policy mean reward per decision."""
    mean_return: float
    parts: list[str]
    seconds: float
    config: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def make_env(config: CollectConfig, num_envs: int):
    """RecSim's native vector env for this collection."""
    if config.env not in ENVS:
        raise UsageError(f"--env: unknown simulator {config.env!r} (choose from {', '.join(ENVS)})")
    from flair_rec.envs.recsim import RecSimVectorEnv

    kwargs = dict(config.env_kwargs)
    kwargs.update(slate_size=config.m, freeze_interests=config.freeze_interests)
    if config.catalog is not None:
        kwargs["catalog"] = read_catalog(config.catalog, config.catalog_options,
                                         kwargs.pop("normalization", "minmax"))
    return RecSimVectorEnv(num_envs=num_envs, **kwargs)


def read_catalog(path: str | Path, options: dict[str, Any], normalization: str = "minmax"):
    """The simulator's ``ItemCatalog``, read as the policy's catalog was (``options``)."""
    from flair_rec.catalog import ItemCatalog

    return ItemCatalog.read(path, normalization=normalization,
                            embedding_cols=options.get("embedding_cols") or None,
                            id_col=options.get("id_col") or None)


def simulator_of_run(policy: TargetPolicy, catalog: str | None) -> tuple[str | None, dict]:
    """A run's own simulator settings: ``(catalog path, env kwargs)`` for :class:`CollectConfig`.

    A run folder knows the RecSim it was trained on (``config.toml``); a bundle does not
    (its catalog comes with ``--catalog``). An explicit ``catalog`` wins over the run's.
    """
    config = getattr(policy, "config", None)
    if config is None or not hasattr(config, "env_kwargs"):
        return catalog, {}
    if "recsim" not in str(config.env_id).lower():
        raise UsageError(f"policy {policy.name} was trained on {config.env_id}; collect rolls "
                         "policies out in RecSim only")
    if catalog is not None:
        return catalog, {}
    # the slate size and interest dynamics are collect's own options (--m, --freeze-interests)
    kwargs = {key: value for key, value in config.env_kwargs.items()
              if key not in ("slate_size", "freeze_interests")}
    return (config.catalog or None), kwargs


def _check(policy: TargetPolicy, env, config: CollectConfig) -> None:
    if not 0.0 <= config.epsilon <= 1.0:
        raise UsageError(f"--epsilon must be in [0, 1], got {config.epsilon}")
    if config.pool not in POOLS:
        raise UsageError(f"--pool must be one of {', '.join(POOLS)}, got {config.pool!r}")
    if config.episodes < 1:
        raise UsageError(f"--episodes must be >= 1, got {config.episodes}")
    if config.m < 1:
        raise UsageError(f"--m must be >= 1, got {config.m}")
    obs_dim = int(env.single_observation_space.shape[0])
    if policy.state_dim and policy.state_dim != obs_dim:
        raise UsageError(f"policy {policy.name} takes states of {policy.state_dim} values but "
                         f"the simulator's observations have {obs_dim}")
    num_items = int(env.action_representations.shape[0])
    if policy.num_items != num_items:
        raise UsageError(f"policy {policy.name} has {policy.num_items} items but the simulator "
                         f"has {num_items} (pass the policy's catalog with --catalog)")
    if not np.array_equal(np.asarray(env.item_ids), policy.item_ids):
        raise UsageError(f"policy {policy.name}: its item ids differ from the simulator's "
                         "catalog (pass the policy's catalog with --catalog)")


def collect(policy: TargetPolicy, out_dir: str | Path, config: CollectConfig, *,
            progress: Any = None) -> CollectSummary:
    """Roll ``policy`` out with epsilon-mixing and log every decision to ``out_dir``.

    ``progress``: an optional :class:`flair_rec.progress.ProgressLines` (finished episodes).
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and list_parts(out_dir):
        raise UsageError(f"--out: {out_dir} already holds a decision log; choose a new folder")
    num_envs = min(config.num_envs, config.episodes)
    env = make_env(config, num_envs)
    _check(policy, env, config)
    manifest = getattr(policy, "manifest", {}) or {}
    provenance = {
        "run_id": str(manifest.get("run_id") or manifest.get("run") or policy.name),
        "policy_version": str(manifest.get("policy_version", "")),
        "index_version": str(manifest.get("index_version", "")),
    }

    start = time.perf_counter()
    with DecisionLogWriter(out_dir, rows_per_part=config.rows_per_part) as writer:
        log = _Collection(policy, config, writer, provenance, num_envs, progress)
        returns = rollout(env, log.act, config.episodes, seed=config.seed,
                          actions_of=lambda output: output[1].slate, on_step=log.on_step,
                          on_episode=log.on_episode, queue=True, spend_autoreset=True)
        log.report()
    parts = writer.parts  # after close: the last part is visible too
    decisions = log.decisions
    if progress is not None:
        progress.finish(f"{decisions} decisions")
    seconds = time.perf_counter() - start
    summary = CollectSummary(
        out=str(out_dir), decisions=decisions, episodes=len(returns),
        mean_reward=log.rewards_sum / max(decisions, 1),
        mean_return=float(np.mean(returns)) if returns else 0.0,
        parts=parts, seconds=seconds, config=asdict(config),
    )
    # "_": pyarrow.dataset / pandas.read_parquet on the folder skip it (only parts are data)
    atomic_write_json(out_dir / SUMMARY_FILE, summary.to_dict())
    return summary


class _Collection:
    """What :func:`collect` does at each step of the shared :func:`rollout`: the policy's
    candidates and epsilon-mixing slate (``act``), and one decision-log row per logged
    sub-env (``on_step``, numbering episodes 0..episodes-1 in the order they start)."""

    def __init__(self, policy: TargetPolicy, config: CollectConfig, writer: Any,
                 provenance: dict[str, str], num_envs: int, progress: Any) -> None:
        self.policy, self.config, self.writer = policy, config, writer
        self.provenance, self.progress = provenance, progress
        self.rng = np.random.default_rng([config.seed, 1])
        self.episode_ids = np.arange(num_envs, dtype=np.int64)  # each slot's episode
        self.next_episode = num_envs
        self.decisions, self.rewards_sum, self.episodes = 0, 0.0, 0
        self.stepped = False

    def act(self, obs: np.ndarray) -> tuple[Any, Any]:
        config = self.config
        cands = self.policy.candidates(np.asarray(obs, dtype=np.float32), config.m)
        sample = sample_slates(cands.candidate_pos, cands.candidate_scores, m=config.m,
                               epsilon=config.epsilon, pool=config.pool,
                               num_items=self.policy.num_items, rng=self.rng)
        return cands, sample

    def on_step(self, step: RolloutStep) -> None:
        self.report()  # the previous step's, now that its episodes are counted
        self.stepped = True
        rows = np.flatnonzero(step.active)  # not the slots the env auto-resets now
        if not rows.size:
            return
        cands, sample = step.output
        self.writer.write(decision_rows(
            rows=rows, **self.provenance, episode_id=self.episode_ids, step=step.lengths,
            env_index=np.arange(len(step.active)), timestamp=time.time(), state=step.obs,
            item_ids=self.policy.item_ids, item_keys=self.policy.item_keys,
            candidates=cands.candidate_pos, candidate_scores=cands.candidate_scores,
            slate=sample.slate, slate_pscore=sample.slate_pscore,
            pscore_item_position=sample.pscore_item_position,
            pscore_cascade=sample.pscore_cascade,
            clicks=step_clicks(step.info, len(step.active), self.config.m),
            reward=step.rewards, terminated=step.terminated, truncated=step.truncated,
            epsilon=self.config.epsilon, query_noise=0.0))
        self.decisions += rows.size
        self.rewards_sum += float(step.rewards[rows].sum())

    def on_episode(self, slot: int, ret: float, length: int) -> None:
        self.episodes += 1
        self.episode_ids[slot] = self.next_episode
        self.next_episode += 1

    def report(self) -> None:
        """The progress line of the last step (finished episodes, decisions so far)."""
        if self.progress is not None and self.stepped:
            self.progress.update(self.episodes, f"{self.decisions} decisions")
