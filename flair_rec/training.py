"""The one training loop for every agent and env (docs/training.md).

Reads top to bottom: build the envs (native vector envs), the agent and the
replay buffer; measure the random-policy and reference returns; then for every
vector step act (uniformly random during the warm-up, else the exploring
agent), step the envs, store the transitions, log every decision, run
``updates_per_step`` updates, and on schedule evaluate (no exploration, a
separate eval vector env with its own seed) and checkpoint (atomically).

Resume: the checkpoint holds the agent, the replay buffer, every RNG state,
the pickled training vector env (so episodes in flight continue exactly; where
an env cannot be pickled, e.g. MuJoCo, its episodes in flight restart from a
reset seeded by ``(seed, global_step)``), the global step, the closed
decision-log parts and the episode counter. ``resume=True`` prunes decision-log
parts and episode rows written after the checkpoint and runs the same
remaining schedule of vector steps, evaluations and checkpoints.
"""

from __future__ import annotations

import dataclasses
import json
import math
import pickle
import random
import shutil
import time
import uuid
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from flair_rec.config import TrainConfig, config_from_dict, dumps_toml, read_toml
from flair_rec.diagnostics import RetrievalDiagnostics, item_value_function
from flair_rec.errors import CheckpointError, ConfigError
from flair_rec.threads import configure_threads
from flair_rec.utils import atomic_path, atomic_write_json, atomic_write_text, sha256_arrays

CHECKPOINT_FORMAT = 1
EVAL_SEED_OFFSET = 1_000_003
REFERENCE_SEED_OFFSET = 2_000_003


# ----------------------------------------------------------------------------- run folder API

@dataclass
class LoadedRun:
    """A trained run, as export and rollouts need it."""

    agent: Any
    """The agent with the checkpoint's weights (``flair_rec.agents.base.Agent``)."""
    config: TrainConfig
    spec: Any
    """``flair_rec.agents.base.EnvSpec`` the agent was built for."""
    item_ids: np.ndarray | None
    """``(N,)`` int64 user-facing item ids of the catalog positions (discrete envs)."""
    representations: np.ndarray | None
    """``(N, D)`` float32 representations the agent retrieved over (discrete envs)."""
    catalog_info: dict[str, Any]
    """``catalog.json``: source, sha256, normalizer, num_items, dim."""
    global_step: int
    """Env steps the checkpoint was taken at."""
    run_id: str


def load_run(run_dir: str | Path) -> LoadedRun:
    """Load ``RUN_DIR`` (config.toml + checkpoint.pt + catalog files); CheckpointError if bad."""
    from flair_rec.agents import make_agent
    from flair_rec.agents.base import AgentConfig, EnvSpec

    run_dir = Path(run_dir)
    ckpt_path = run_dir / "checkpoint.pt"
    if not (run_dir / "config.toml").is_file() or not ckpt_path.is_file():
        raise CheckpointError(f"{run_dir}: not a run folder (needs config.toml and checkpoint.pt)")
    config = config_from_dict(read_toml(run_dir / "config.toml"), str(run_dir / "config.toml"))
    ckpt = _read_checkpoint(ckpt_path)
    spec = EnvSpec(**ckpt["spec"])
    agent = make_agent(config.agent, spec=spec, config=_agent_config(AgentConfig, config),
                       seed=config.seed)
    agent.load_state_dict(ckpt["agent"])
    info: dict[str, Any] = {}
    item_ids = representations = None
    if (run_dir / "catalog.json").is_file():
        info = json.loads((run_dir / "catalog.json").read_text())
        item_ids = np.load(run_dir / "item_ids.npy")
        representations = np.load(run_dir / "representations.npy")
    return LoadedRun(agent=agent, config=config, spec=spec, item_ids=item_ids,
                     representations=representations, catalog_info=info,
                     global_step=int(ckpt["global_step"]), run_id=str(ckpt["run_id"]))


def _read_checkpoint(path: Path) -> dict[str, Any]:
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is a user-facing error
        raise CheckpointError(f"{path}: cannot read checkpoint ({type(exc).__name__})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: not a flair-rec checkpoint (format {CHECKPOINT_FORMAT})")
    return ckpt


def _agent_config(cls: type, config: TrainConfig) -> Any:
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(config.agent_config) - names)
    if unknown:
        raise ConfigError(f"agent.{unknown[0]}: unknown agent key; valid: "
                          f"{', '.join(sorted(names))}")
    values = {key: tuple(v) if isinstance(v, list) else v for key, v in config.agent_config.items()}
    return cls(**values)


# ----------------------------------------------------------------------------- env helpers

def make_envs(config: TrainConfig, num_envs: int, seed: int, catalog: Any = None) -> Any:
    """The vector env of ``config`` (native where the env has one)."""
    from flair_rec.envs import make_vector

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
    import gymnasium as gym

    space = env.single_action_space
    if isinstance(space, gym.spaces.Discrete):
        return actions[:, 0]
    return actions


class _Stepper:
    """Steps a vector env and resets finished sub-envs at once, under any autoreset mode.

    ``step`` returns ``next_obs`` for the agent to act on next (reset observations
    where an episode ended) and the *true* next observation of each transition
    (the final one where an episode ended). In gymnasium's NEXT_STEP (and DISABLED)
    mode finished sub-envs are reset right away with ``reset(options={"reset_mask"})``
    so no env step is spent on an auto-reset; in SAME_STEP mode the final
    observations come from ``info["final_obs"]``.
    """

    def __init__(self, env: Any) -> None:
        self.env = env
        self.mode = _autoreset_mode(env)

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, ...]:
        env = self.env
        next_obs, rewards, terminated, truncated, info = env.step(_to_env_actions(env, actions))
        next_obs = np.asarray(next_obs)
        rewards = np.asarray(rewards, dtype=np.float64)
        terminated = np.asarray(terminated, dtype=bool)
        truncated = np.asarray(truncated, dtype=bool)
        done = terminated | truncated
        final_obs = next_obs
        if done.any():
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


def _clicks(info: dict, batch: int, slate_size: int) -> np.ndarray | None:
    clicks = info.get("clicks")
    if clicks is None:
        return None
    return np.asarray(clicks, dtype=np.int8).reshape(batch, slate_size)


# ----------------------------------------------------------------------------- the trainer

class Trainer:
    """One training run in ``run_dir`` (fresh or resumed)."""

    def __init__(self, config: TrainConfig, run_dir: str | Path, *, resume: bool = False,
                 progress: bool = False) -> None:
        from flair_rec.agents import make_agent
        from flair_rec.agents.base import AgentConfig, EnvSpec
        from flair_rec.logs import DecisionLogWriter, EpisodeLog, prune_parts
        from flair_rec.replay import ReplayBuffer

        self.config = config
        self.run_dir = Path(run_dir)
        self.show_progress = progress
        self.ckpt_path = self.run_dir / "checkpoint.pt"
        saved = self._prepare_run_dir(resume)

        configure_threads(torch_threads=config.threads, faiss_threads=1)
        random.seed(config.seed)
        np.random.seed(config.seed % 2**32)
        torch.manual_seed(config.seed)
        self.rng = np.random.default_rng(config.seed)

        self.catalog = self._read_catalog()
        self.env = make_envs(config, config.num_envs, config.seed, self.catalog)
        self.eval_env = make_envs(config, min(config.eval_envs, config.eval_episodes),
                                  config.seed + EVAL_SEED_OFFSET, self.catalog)
        self.spec = EnvSpec.from_env(self.env)
        self.agent_config = _agent_config(AgentConfig, config)
        self.agent = make_agent(config.agent, spec=self.spec, config=self.agent_config,
                                seed=config.seed)
        self.buffer = ReplayBuffer(config.buffer_size, self.spec.obs_shape,
                                   self.spec.action_shape, self.spec.action_dtype,
                                   query_shape=getattr(self.agent, "query_shape", None))
        self.item_ids, self.index_version = self._write_catalog_files()

        n = config.num_envs
        self.global_step = 0
        self.vector_step = 0
        self.next_episode = n
        self.episode_ids = np.arange(n, dtype=np.int64)
        self.episode_returns = np.zeros(n)
        self.episode_lengths = np.zeros(n, dtype=np.int64)
        self.episodes_done = 0
        self.eval_count = 0
        self.eval_history: list[dict[str, float]] = []
        self.recent_returns: deque[float] = deque(maxlen=50)
        self.updates = 0
        self.last_metrics: dict[str, float] = {}
        self.stepper = _Stepper(self.env)

        self.episode_log = EpisodeLog(self.run_dir / "episodes.parquet")
        slates = self.run_dir / "slates"
        if saved is not None:
            self.run_id = str(saved["run_id"])
            self.references = dict(saved["references"])
            prune_parts(slates, saved["log_parts"]) if slates.exists() else None
            self.episode_log.truncate(int(saved["global_step"]))
            self.obs = self._restore(saved)
            start_part = len(saved["log_parts"])
        else:
            self.run_id = f"{self.run_dir.name}-{uuid.uuid4().hex[:8]}"
            self.references = self._measure_references()
            self.obs, _ = self.env.reset(seed=config.seed)
            start_part = 0
        self.log_parts: list[str] = list(saved["log_parts"]) if saved is not None else []
        self.writer = (DecisionLogWriter(slates, rows_per_part=config.rows_per_part,
                                         start_part=start_part)
                       if config.log_decisions else None)
        self._write_summary(final=False)

    # ------------------------------------------------------------------ set-up

    def _prepare_run_dir(self, resume: bool) -> dict[str, Any] | None:
        """Create RUN_DIR / check it for resume; returns the checkpoint when resuming."""
        config_path = self.run_dir / "config.toml"
        text = dumps_toml(self.config.to_dict())
        if resume and config_path.is_file():
            saved_config = config_from_dict(read_toml(config_path), str(config_path))
            if saved_config != self.config:
                diff = _config_diff(saved_config, self.config)
                raise CheckpointError(f"{self.run_dir}: --resume needs the run's own config; "
                                      f"differs in {diff}")
            if self.ckpt_path.is_file():
                return _read_checkpoint(self.ckpt_path)
        elif resume:
            raise CheckpointError(f"{self.run_dir}: nothing to resume (no config.toml); run "
                                  "without --resume to start")
        if self.ckpt_path.exists():
            raise CheckpointError(f"{self.run_dir}: already holds a run; pass --resume to "
                                  "continue it or choose another --out")
        # A folder without a checkpoint holds at most a run killed before its first
        # checkpoint: start it again from scratch.
        self.run_dir.mkdir(parents=True, exist_ok=True)
        for stale in ("episodes.parquet", "summary.json"):
            (self.run_dir / stale).unlink(missing_ok=True)
        if (self.run_dir / "slates").is_dir():
            shutil.rmtree(self.run_dir / "slates")
        atomic_write_text(config_path, text)
        return None

    def _read_catalog(self) -> Any:
        if not self.config.catalog:
            return None
        from flair_rec.catalog import ItemCatalog

        return ItemCatalog.read(self.config.catalog)

    def _write_catalog_files(self) -> tuple[np.ndarray | None, str]:
        """representations.npy, item_ids.npy, catalog.json (discrete envs); index version."""
        reps = self.spec.representations
        if reps is None:
            return None, ""
        if self.catalog is not None:
            item_ids = np.asarray(self.catalog.item_ids, dtype=np.int64)
            info = {"source": str(Path(self.config.catalog).resolve()),
                    "sha256": self.catalog.sha256,
                    "normalizer": self.catalog.normalizer.to_dict(),
                    "string_ids": self.catalog.string_ids is not None}
        else:
            item_ids = np.arange(reps.shape[0], dtype=np.int64)
            info = {"source": None, "sha256": sha256_arrays(item_ids, reps),
                    "normalizer": {"kind": "none", "params": {}}, "string_ids": False}
        info.update(representations_sha256=sha256_arrays(reps), num_items=int(reps.shape[0]),
                    dim=int(reps.shape[1]), env=self.config.env,
                    env_id=self.config.env_id, item_ids_file="item_ids.npy",
                    representations_file="representations.npy")
        with atomic_path(self.run_dir / "representations.npy") as tmp:
            with open(tmp, "wb") as handle:
                np.save(handle, reps)
        with atomic_path(self.run_dir / "item_ids.npy") as tmp:
            with open(tmp, "wb") as handle:
                np.save(handle, item_ids)
        atomic_write_json(self.run_dir / "catalog.json", info)
        return item_ids, str(info["sha256"])

    # ------------------------------------------------------------------ acting

    def _random_actions(self, batch: int) -> tuple[np.ndarray, np.ndarray | None,
                                                   np.ndarray | None]:
        """Uniform actions and, for slates, their exact propensities."""
        spec = self.spec
        if not spec.discrete:
            low = np.asarray(spec.action_low, dtype=np.float32)
            high = np.asarray(spec.action_high, dtype=np.float32)
            return self.rng.uniform(low, high, (batch, spec.action_dim)).astype(np.float32), \
                None, None
        n, m = spec.num_items, spec.slate_size
        if m == 1:
            actions = self.rng.integers(0, n, (batch, 1), dtype=np.int64)
        else:  # m distinct items per row
            actions = np.argsort(self.rng.random((batch, n)), axis=1)[:, :m].astype(np.int64)
        # P(ordered slate) = prod_j 1 / (N - j); each item sits at its position w.p. 1/N
        slate_pscore = np.full(batch, float(np.prod(1.0 / (n - np.arange(m)))))
        return actions, slate_pscore, np.full((batch, m), 1.0 / n)

    def _log(self, obs: np.ndarray, decision: Any, actions: np.ndarray, rewards: np.ndarray,
             terminated: np.ndarray, truncated: np.ndarray, info: dict, valid: np.ndarray,
             episode_ids: np.ndarray, steps: np.ndarray, epsilon: float, query_noise: float,
             slate_pscore: np.ndarray | None, pscore_item_position: np.ndarray | None) -> None:
        """Append the valid rows of one vector step to the decision log."""
        if self.writer is None or not valid.any():
            return
        rows = np.flatnonzero(valid)
        count = len(rows)
        ids = self.item_ids

        def item(x: np.ndarray | None) -> np.ndarray | None:
            if x is None:
                return None
            x = np.asarray(x)[rows]
            return ids[x] if ids is not None else None

        clicks = _clicks(info, len(valid), self.spec.slate_size)
        version = f"{self.run_id}@{self.global_step}"
        now = np.datetime64(int(time.time() * 1e6), "us")
        columns: dict[str, Any] = {
            "run_id": [self.run_id] * count,
            "policy_version": [version] * count,
            "index_version": [self.index_version] * count,
            "episode_id": episode_ids[rows],
            "step": steps[rows].astype(np.int32),
            "env_index": rows.astype(np.int32),
            "timestamp": np.full(count, now),
            "state": np.asarray(obs, dtype=np.float32).reshape(len(valid), -1)[rows],
            "reward": rewards[rows],
            "terminated": terminated[rows],
            "truncated": truncated[rows],
            "epsilon": np.full(count, epsilon, dtype=np.float32),
            "query_noise": np.full(count, query_noise, dtype=np.float32),
        }
        if self.spec.discrete:
            columns["slate_ids"] = item(actions)
            if decision is not None and decision.candidate_ids is not None:
                columns["candidate_ids"] = item(decision.candidate_ids)
                columns["candidate_scores"] = np.asarray(decision.candidate_scores,
                                                         dtype=np.float32)[rows]
            if slate_pscore is not None:
                slate_pscore = np.asarray(slate_pscore, dtype=np.float64)
                columns["slate_pscore"] = slate_pscore[rows]
                cascade = self._pscore_cascade(decision, actions, slate_pscore)
                if cascade is not None:
                    columns["pscore_cascade"] = cascade[rows]
            if pscore_item_position is not None:
                columns["pscore_item_position"] = np.asarray(pscore_item_position,
                                                             dtype=np.float64)[rows]
        if clicks is not None:
            columns["clicks"] = clicks[rows]
        self.writer.write(columns)

    def _pscore_cascade(self, decision: Any, actions: np.ndarray,
                        slate_pscore: np.ndarray) -> np.ndarray | None:
        """P(slate[:j+1]) of each logged slate (B, m) for the ``pscore_cascade`` column.

        Warm-up slates are uniform; an agent's epsilon-mixing slate is recomputed from its
        logged candidates and scores with the pool whose whole-slate probability reproduces
        ``slate_pscore`` (the DQN oracle always draws from the catalog, the others from
        ``exploration_pool``). None -- a null column, never a made-up number -- if neither does.
        """
        from flair_rec.errors import UsageError
        from flair_rec.propensity import prefix_probabilities, uniform_prefix_probabilities

        actions = np.asarray(actions, dtype=np.int64).reshape(len(slate_pscore), -1)
        batch, m = actions.shape
        if decision is None:
            return uniform_prefix_probabilities(self.spec.num_items, m, batch)
        if m == 1:
            return slate_pscore[:, None]
        if decision.candidate_ids is None:
            return None
        first = self.agent_config.exploration_pool
        for pool in (first, *(p for p in ("candidates", "catalog") if p != first)):
            try:
                prefix = prefix_probabilities(actions, decision.candidate_ids,
                                              decision.candidate_scores,
                                              epsilon=decision.epsilon, pool=pool,
                                              num_items=self.spec.num_items)
            except UsageError:  # this pool holds fewer than m items: not the one drawn from
                continue
            if np.allclose(prefix[:, -1], slate_pscore, rtol=1e-12, atol=0.0):
                return prefix
        return None

    # ------------------------------------------------------------------ references & eval

    def _measure_references(self) -> dict[str, float | None]:
        """Random-policy and reference (best item / planner) returns of this env."""
        episodes = self.config.reference_episodes
        out: dict[str, float | None] = {"random_return": None, "reference_return": None,
                                        "reference": None}
        if episodes == 0:
            return out
        env = make_envs(self.config, min(self.config.eval_envs, episodes),
                        self.config.seed + REFERENCE_SEED_OFFSET, self.catalog)
        rng = np.random.default_rng(self.config.seed + REFERENCE_SEED_OFFSET)
        seed = self.config.seed + REFERENCE_SEED_OFFSET

        def random_policy(obs: np.ndarray) -> np.ndarray:
            if not self.spec.discrete:
                low = np.asarray(self.spec.action_low, dtype=np.float32)
                high = np.asarray(self.spec.action_high, dtype=np.float32)
                return rng.uniform(low, high, (len(obs), self.spec.action_dim)).astype(np.float32)
            n, m = self.spec.num_items, self.spec.slate_size
            return np.argsort(rng.random((len(obs), n)), axis=1)[:, :m].astype(np.int64) \
                if m > 1 else rng.integers(0, n, (len(obs), 1), dtype=np.int64)

        out["random_return"] = _rollout_returns(env, random_policy, episodes, seed)
        reference = _reference_policy(env, self.spec)
        if reference is not None:
            name, policy = reference
            out["reference"] = name
            out["reference_return"] = _rollout_returns(env, policy, episodes, seed)
        elif "MineWorld" in self.config.env_id:
            out["reference_return"] = _planner_return(self.config, episodes, seed)
            out["reference"] = "planner" if out["reference_return"] is not None else None
        env.close()
        return out

    def evaluate(self) -> float:
        """Mean return of ``eval_episodes`` greedy episodes on the eval env (logged)."""
        config = self.config
        env = self.eval_env
        n = env.num_envs
        quota = np.full(n, config.eval_episodes // n)
        quota[: config.eval_episodes % n] += 1
        obs, _ = env.reset(seed=config.seed + EVAL_SEED_OFFSET + 7919 * self.eval_count)
        stepper = _Stepper(env)
        finished = np.zeros(n, dtype=np.int64)
        returns_now = np.zeros(n)
        lengths = np.zeros(n, dtype=np.int64)
        ids = self.next_episode + np.arange(n)
        self.next_episode += n
        returns: list[float] = []
        rows: list[dict[str, Any]] = []
        diagnostics = self._diagnostics()
        while (finished < quota).any():
            decision = self.agent.act(obs, explore=False, step=self.global_step)
            next_obs, _, rewards, terminated, truncated, info = stepper.step(decision.actions)
            active = finished < quota
            if diagnostics is not None:
                diagnostics.observe(obs, decision.candidate_ids, decision.candidate_scores,
                                    decision.queries, active)
            self._log(obs, decision, decision.actions, rewards, terminated, truncated, info,
                      active, ids, lengths, decision.epsilon, decision.query_noise,
                      decision.slate_pscore, decision.pscore_item_position)
            returns_now += np.where(active, rewards, 0.0)
            lengths += active
            for i in np.flatnonzero(active & (terminated | truncated)):
                returns.append(float(returns_now[i]))
                rows.append(self._episode_row(int(ids[i]), returns_now[i], lengths[i], True))
                finished[i] += 1
                returns_now[i] = 0.0
                lengths[i] = 0
                ids[i] = self.next_episode
                self.next_episode += 1
            obs = next_obs
        self.episode_log.append(rows)
        self.eval_count += 1
        mean = float(np.mean(returns))
        entry: dict[str, Any] = {"global_step": self.global_step, "return": mean}
        if diagnostics is not None:
            entry["diagnostics"] = diagnostics.summary()
        self.eval_history.append(entry)
        return mean

    def _diagnostics(self) -> RetrievalDiagnostics | None:
        """Retrieval diagnostics for this evaluation, when the eval env knows item values."""
        values = item_value_function(self.eval_env)
        if values is None or not self.spec.discrete or not self.config.diagnostics:
            return None
        low, high = self.spec.query_bounds()
        learner = getattr(getattr(self.agent, "core", self.agent), "selection", None)
        teacher = None
        if learner is not None and hasattr(learner, "q"):
            reps = torch.from_numpy(self.spec.representations)

            def teacher(states: np.ndarray) -> np.ndarray:
                with torch.no_grad():
                    state = torch.as_tensor(states, dtype=torch.float32).reshape(
                        len(states), -1)
                    return learner.q.score_catalog(state, reps).argmax(dim=1).numpy()
        return RetrievalDiagnostics(values, low, high, teacher)

    def _episode_row(self, episode: int, ret: float, length: int, is_eval: bool) -> dict:
        return {"run_id": self.run_id, "agent": self.config.agent, "env": self.config.env,
                "seed": self.config.seed, "global_step": self.global_step, "episode": episode,
                "return": float(ret), "length": int(length), "eval": is_eval,
                "wall_time": time.time()}

    # ------------------------------------------------------------------ checkpoints

    def checkpoint(self) -> None:
        """Close the open log part, flush the episode log, write checkpoint.pt atomically."""
        if self.writer is not None:
            self.writer.close_part()
            self.log_parts = list(self.writer.parts)
        self.episode_log.flush()
        try:
            env_state = pickle.dumps(self.env)
        except Exception:  # noqa: BLE001 - e.g. MuJoCo handles: episodes restart on resume
            env_state = None
        state = {
            "format": CHECKPOINT_FORMAT,
            "config": self.config.to_dict(),
            "run_id": self.run_id,
            "spec": {f.name: getattr(self.spec, f.name) for f in dataclasses.fields(self.spec)},
            "global_step": self.global_step,
            "vector_step": self.vector_step,
            "agent": self.agent.state_dict(),
            "replay": self.buffer.state_dict(),
            "rng": self.rng.bit_generator.state,
            "np_global_rng": np.random.get_state(),
            "py_rng": random.getstate(),
            "torch_rng": torch.get_rng_state(),
            "env_state": env_state,
            "obs": np.asarray(self.obs).copy(),
            "episode_ids": self.episode_ids.copy(),
            "episode_returns": self.episode_returns.copy(),
            "episode_lengths": self.episode_lengths.copy(),
            "next_episode": self.next_episode,
            "episodes_done": self.episodes_done,
            "eval_count": self.eval_count,
            "eval_history": list(self.eval_history),
            "recent_returns": list(self.recent_returns),
            "updates": self.updates,
            "log_parts": list(self.log_parts),
            "references": dict(self.references),
        }
        with atomic_path(self.ckpt_path) as tmp:
            torch.save(state, tmp)

    def _restore(self, saved: dict[str, Any]) -> np.ndarray:
        """Load a checkpoint's state into this trainer; returns the obs to act on."""
        self.global_step = int(saved["global_step"])
        self.vector_step = int(saved["vector_step"])
        self.agent.load_state_dict(saved["agent"])
        self.buffer.load_state_dict(saved["replay"])
        self.rng.bit_generator.state = saved["rng"]
        np.random.set_state(saved["np_global_rng"])
        random.setstate(saved["py_rng"])
        torch.set_rng_state(saved["torch_rng"])
        self.next_episode = int(saved["next_episode"])
        self.episodes_done = int(saved["episodes_done"])
        self.eval_count = int(saved["eval_count"])
        self.eval_history = list(saved["eval_history"])
        self.recent_returns.extend(saved["recent_returns"])
        self.updates = int(saved["updates"])
        if saved["env_state"] is not None:
            self.env.close()
            self.env = pickle.loads(saved["env_state"])
            self.stepper = _Stepper(self.env)
            self.episode_ids = np.asarray(saved["episode_ids"]).copy()
            self.episode_returns = np.asarray(saved["episode_returns"]).copy()
            self.episode_lengths = np.asarray(saved["episode_lengths"]).copy()
            return np.asarray(saved["obs"]).copy()
        # The env could not be pickled: episodes in flight restart (same remaining schedule).
        n = self.config.num_envs
        self.episode_ids = self.next_episode + np.arange(n, dtype=np.int64)
        self.next_episode += n
        obs, _ = self.env.reset(seed=self.config.seed + self.global_step)
        return obs

    # ------------------------------------------------------------------ the loop

    def run(self, *, stop_after_vector_steps: int | None = None,
            on_step: Callable[[Trainer], None] | None = None) -> dict[str, Any]:
        """Run the remaining schedule; returns the summary (also written to summary.json)."""
        config = self.config
        n = config.num_envs
        total = config.vector_steps
        start_time = time.perf_counter()
        start_step = self.global_step
        progress = _Progress(self, total) if self.show_progress else None
        try:
            while self.vector_step < total:
                if stop_after_vector_steps is not None and stop_after_vector_steps <= 0:
                    break
                self._vector_step()
                if stop_after_vector_steps is not None:
                    stop_after_vector_steps -= 1
                before, after = self.global_step - n, self.global_step
                if config.eval_every and before // config.eval_every != after // config.eval_every:
                    self.evaluate()
                last = self.vector_step >= total
                if last and (not self.eval_history
                             or self.eval_history[-1]["global_step"] != self.global_step):
                    self.evaluate()
                if last or (config.checkpoint_every and
                            before // config.checkpoint_every != after // config.checkpoint_every):
                    self.checkpoint()
                if progress is not None:
                    progress.update(time.perf_counter() - start_time, start_step)
                if on_step is not None:
                    on_step(self)
        finally:
            if progress is not None:
                progress.close()
        self.wall_time = time.perf_counter() - start_time
        self.steps_per_second = (self.global_step - start_step) / max(self.wall_time, 1e-9)
        finished = self.vector_step >= total
        if finished and self.writer is not None:
            self.writer.close()
        self.episode_log.flush()
        return self._write_summary(final=finished)

    def _vector_step(self) -> None:
        config = self.config
        obs = self.obs
        warmup = self.global_step < config.warmup_steps
        if warmup:
            decision = None
            actions, slate_pscore, item_pscore = self._random_actions(config.num_envs)
            queries = None
            epsilon, query_noise = 1.0, 0.0
        else:
            decision = self.agent.act(obs, explore=True, step=self.global_step)
            actions = decision.actions
            slate_pscore, item_pscore = decision.slate_pscore, decision.pscore_item_position
            queries = decision.queries
            epsilon, query_noise = float(decision.epsilon), float(decision.query_noise)
        if queries is None and self.buffer.queries is not None:
            # warm-up: the query that "retrieved" a random item is its representation
            queries = self._random_queries(actions)
        next_obs, final_obs, rewards, terminated, truncated, info = self.stepper.step(actions)
        self._log(obs, decision, actions, rewards, terminated, truncated, info,
                  np.ones(config.num_envs, dtype=bool), self.episode_ids, self.episode_lengths,
                  epsilon, query_noise, slate_pscore, item_pscore)
        self.buffer.add(obs, actions, rewards, final_obs, terminated, queries=queries)
        self.episode_returns += rewards
        self.episode_lengths += 1
        self.vector_step += 1
        self.global_step = self.vector_step * config.num_envs
        done_rows = []
        for i in np.flatnonzero(terminated | truncated):
            done_rows.append(self._episode_row(int(self.episode_ids[i]), self.episode_returns[i],
                                               self.episode_lengths[i], False))
            self.recent_returns.append(float(self.episode_returns[i]))
            self.episodes_done += 1
            self.episode_returns[i] = 0.0
            self.episode_lengths[i] = 0
            self.episode_ids[i] = self.next_episode
            self.next_episode += 1
        if done_rows:
            self.episode_log.append(done_rows)
        self.obs = next_obs
        batch_size = self.agent_config.batch_size
        if self.global_step > config.warmup_steps and len(self.buffer) >= batch_size:
            for _ in range(config.updates_per_step):
                batch = self.buffer.sample(batch_size, self.rng)
                self.last_metrics = self.agent.update(batch)
                self.updates += 1

    def _random_queries(self, actions: np.ndarray) -> np.ndarray:
        """Warm-up queries for agents that store them: the chosen item's representation,
        repeated over the query slots (B, q, D)."""
        q_shape = self.buffer.query_shape
        assert q_shape is not None
        if self.spec.discrete:
            reps = self.spec.representations[np.asarray(actions)[:, 0]]  # (B, D)
        else:
            reps = np.asarray(actions, dtype=np.float32)
        return np.broadcast_to(reps[:, None, :], (len(reps), *q_shape)).astype(np.float32)

    # ------------------------------------------------------------------ summary

    def _write_summary(self, *, final: bool) -> dict[str, Any]:
        refs = self.references
        final_return = self.eval_history[-1]["return"] if self.eval_history else None
        rnd, ref = refs.get("random_return"), refs.get("reference_return")
        gap = gap_closed(final_return, rnd, ref)
        best = max(self.eval_history, key=lambda h: h["return"]) if self.eval_history else None
        summary = {
            "run_id": self.run_id, "env": self.config.env, "env_id": self.config.env_id,
            "agent": self.config.agent, "seed": self.config.seed, "finished": final,
            "global_step": self.global_step, "steps": self.config.steps,
            "episodes": self.episodes_done, "updates": self.updates,
            "random_return": rnd, "reference_return": ref, "reference": refs.get("reference"),
            "final_eval_return": final_return, "gap_closed_percent": gap,
            "best_eval_return": best["return"] if best else None,
            "best_eval_step": best["global_step"] if best else None,
            "eval_history": self.eval_history,
            "recent_train_return": (float(np.mean(self.recent_returns))
                                    if self.recent_returns else None),
            "wall_time_s": getattr(self, "wall_time", None),
            "steps_per_second": getattr(self, "steps_per_second", None),
        }
        atomic_write_json(self.run_dir / "summary.json", summary)
        return summary

    def close(self) -> None:
        """Close the envs (and the log writer if still open)."""
        self.env.close()
        self.eval_env.close()


def train(config: TrainConfig, run_dir: str | Path, *, resume: bool = False,
          progress: bool = False) -> dict[str, Any]:
    """Train (or resume) a run in ``run_dir``; returns the summary dict."""
    trainer = Trainer(config, run_dir, resume=resume, progress=progress)
    try:
        return trainer.run()
    finally:
        trainer.close()


# ----------------------------------------------------------------------------- helpers

def _config_diff(a: TrainConfig, b: TrainConfig) -> str:
    da, db = a.to_dict(), b.to_dict()
    diffs = []
    for table in ("run", "env", "agent"):
        for key in sorted(set(da[table]) | set(db[table])):
            if da[table].get(key) != db[table].get(key):
                diffs.append(f"{table}.{key} ({da[table].get(key)!r} != {db[table].get(key)!r})")
    return ", ".join(diffs[:3]) + (" ..." if len(diffs) > 3 else "")


def _rollout_returns(env: Any, policy: Callable[[np.ndarray], np.ndarray], episodes: int,
                     seed: int) -> float:
    """Mean return of ``episodes`` episodes of ``policy`` (obs -> (B, m) actions)."""
    n = env.num_envs
    quota = np.full(n, episodes // n)
    quota[: episodes % n] += 1
    obs, _ = env.reset(seed=seed)
    stepper = _Stepper(env)
    finished = np.zeros(n, dtype=np.int64)
    running = np.zeros(n)
    returns: list[float] = []
    while (finished < quota).any():
        next_obs, _, rewards, terminated, truncated, _ = stepper.step(policy(obs))
        active = finished < quota
        running += np.where(active, rewards, 0.0)
        for i in np.flatnonzero(active & (terminated | truncated)):
            returns.append(float(running[i]))
            running[i] = 0.0
            finished[i] += 1
        obs = next_obs
    return float(np.mean(returns))


def _reference_policy(env: Any, spec: Any) -> tuple[str, Callable] | None:
    """RecSim's best-item policy (``best_item(states)`` on the env), else None."""
    for target in (env, getattr(env, "unwrapped", env)):
        best_item = getattr(target, "best_item_reference", getattr(target, "best_item", None))
        if callable(best_item):
            def best(obs: np.ndarray, best_item: Callable = best_item) -> np.ndarray:
                return np.asarray(best_item(obs), dtype=np.int64).reshape(len(obs), -1)

            return "best-item", best
    return None


def _planner_return(config: TrainConfig, episodes: int, seed: int) -> float | None:
    """MineWorld: mean return of the scripted planner over ``episodes`` resets."""
    import gymnasium as gym

    import flair_rec.envs  # noqa: F401 - registers the env ids

    try:
        from flair_rec.envs.mineworld_planner import optimal_return
    except ImportError:
        return None
    returns = []
    env = gym.make(config.env_id, **config.env_kwargs)
    for episode in range(episodes):
        env.reset(seed=seed + episode)
        try:
            returns.append(optimal_return(env))
        except ValueError:  # no plan within the step budget: the episode earns its shaping only
            returns.append(0.0)
    env.close()
    return float(np.mean(returns))


class _Progress:
    """rich progress bar: env steps, episode return, eval return, steps/s."""

    def __init__(self, trainer: Trainer, total_vector_steps: int) -> None:
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeRemainingColumn,
        )

        self.trainer = trainer
        self.progress = Progress(
            TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
            TextColumn("return {task.fields[ret]}"), TextColumn("eval {task.fields[eval]}"),
            TextColumn("{task.fields[sps]} steps/s"), TimeRemainingColumn(),
            transient=False,
        )
        self.progress.start()
        cfg = trainer.config
        self.task = self.progress.add_task(f"{cfg.agent} on {cfg.env}",
                                           total=total_vector_steps * cfg.num_envs,
                                           completed=trainer.global_step, ret="-", eval="-",
                                           sps="-")
        self.last = 0.0

    def update(self, elapsed: float, start_step: int) -> None:
        t = self.trainer
        if elapsed - self.last < 0.25 and t.vector_step < t.config.vector_steps:
            return
        self.last = elapsed
        ret = f"{np.mean(t.recent_returns):.2f}" if t.recent_returns else "-"
        ev = f"{t.eval_history[-1]['return']:.2f}" if t.eval_history else "-"
        sps = f"{(t.global_step - start_step) / max(elapsed, 1e-9):.0f}"
        self.progress.update(self.task, completed=min(t.global_step, t.config.steps), ret=ret,
                             eval=ev, sps=sps)

    def close(self) -> None:
        self.progress.stop()


def gap_closed(final: float | None, random_return: float | None,
               reference_return: float | None) -> float | None:
    """Percentage of the random -> reference gap closed by ``final`` (None if undefined)."""
    if final is None or random_return is None or reference_return is None:
        return None
    if not math.isfinite(reference_return - random_return) or reference_return <= random_return:
        return None
    return 100.0 * (final - random_return) / (reference_return - random_return)
