"""The one training loop for every agent and env (docs/training.md).

Reads top to bottom: build the envs (native vector envs), the agent and the
replay buffer; measure the random-policy and reference returns; then for every
vector step act (uniformly random during the warm-up, else the exploring
agent), step the envs, store the transitions, log every decision, run
``updates_per_step`` updates, and on schedule evaluate (no exploration, a
separate eval vector env with its own seed) and checkpoint (atomically).

Resume: the checkpoint holds the agent, the replay buffer, every RNG state,
the training vector env's state (as arrays, ``flair_rec.checkpoints.env_state``, so
episodes in flight continue exactly; where an env does not expose its state, its
episodes in flight restart from a reset seeded by ``(seed, global_step)``), the
global step, the closed decision-log parts and the episode counter. It is plain
data and loads with ``torch.load(weights_only=True)``: nothing in a run folder is
unpickled. ``resume=True`` first checks the run's catalog (absolute path and
content hash, ``catalog.json``) and loads the checkpoint into the agent, the
buffer and the envs, then prunes decision-log parts and episode rows written
after the checkpoint and runs the same remaining schedule of vector steps,
evaluations and checkpoints. A refused resume changes no file of the run.
"""

from __future__ import annotations

import dataclasses
import math
import shutil
import time
import uuid
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from flair_rec.agents import make_agent
from flair_rec.catalog import ItemCatalog
from flair_rec.checkpoints import (
    env_state,
    global_rng_states,
    keep_copy,
    save_checkpoint,
)
from flair_rec.config import TrainConfig, config_from_dict, dumps_toml, read_toml
from flair_rec.diagnostics import RetrievalDiagnostics, item_value_function
from flair_rec.errors import CheckpointError, UsageError
from flair_rec.item_keys import ITEM_KEYS_FILE, KeyMap, write_item_keys
from flair_rec.logs import DecisionLogWriter, EpisodeLog, decision_rows, prune_parts
from flair_rec.profiling import stage
from flair_rec.propensity import prefix_probabilities, uniform_prefix_probabilities
from flair_rec.replay import ReplayBuffer
from flair_rec.spec import AgentConfig, EnvSpec
from flair_rec.threads import configure_threads
from flair_rec.training.rollout import (
    RolloutStep,
    Stepper,
    make_envs,
    planner_return,
    reference_policy,
    rollout,
    rollout_returns,
    step_clicks,
)
from flair_rec.training.run_folder import (
    CHECKPOINT_FORMAT,
    BitGeneratorState,
    EnvState,
    GlobalRngs,
    build_agent_config,
    config_diff,
    load_into,
    load_npy,
    read_catalog_info,
    read_run_checkpoint,
    recorded_catalog_config,
)
from flair_rec.utils import (
    atomic_path,
    atomic_write_json,
    atomic_write_text,
    package_versions,
    seed_everything,
    sha256_arrays,
)

EVAL_SEED_OFFSET = 1_000_003
REFERENCE_SEED_OFFSET = 2_000_003


class Trainer:
    """One training run in ``run_dir`` (fresh or resumed)."""

    def __init__(self, config: TrainConfig, run_dir: str | Path, *, resume: bool = False,
                 progress: bool = False) -> None:

        config = recorded_catalog_config(config)
        self.config = config
        self.run_dir = Path(run_dir)
        self.show_progress = progress
        self.ckpt_path = self.run_dir / "checkpoint.pt"
        self.catalog = self._read_catalog()  # reads only: before the run folder is touched
        saved = self._prepare_run_dir(resume)
        self.resuming = saved is not None

        configure_threads(torch_threads=config.threads, faiss_threads=1)
        seed_everything(config.seed)
        self.rng = np.random.default_rng(config.seed)

        if self.resuming:
            self._check_resume_catalog()
        self.env = make_envs(config, config.num_envs, config.seed, self.catalog)
        self.eval_env = make_envs(config, min(config.eval_envs, config.eval_episodes),
                                  config.seed + EVAL_SEED_OFFSET, self.catalog)
        self.spec = EnvSpec.from_env(self.env)
        self.agent_config = build_agent_config(AgentConfig, config)
        self.agent = make_agent(config.agent, spec=self.spec, config=self.agent_config,
                                seed=config.seed)
        self.buffer = ReplayBuffer(config.buffer_size, self.spec.obs_shape,
                                   self.spec.action_shape, self.spec.action_dtype,
                                   query_shape=getattr(self.agent, "query_shape", None),
                                   candidate_shape=getattr(self.agent, "candidate_shape", None))
        self.item_ids, self.index_version = self._write_catalog_files()
        self.key_map = None  # string-id catalogs: the keys logged next to the int64 ids
        if self.catalog is not None and self.catalog.string_ids is not None:

            self.key_map = KeyMap(self.catalog.item_keys)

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
        self.stepper = Stepper(self.env)

        self.episode_log = EpisodeLog(self.run_dir / "episodes.parquet")
        slates = self.run_dir / "slates"
        if saved is not None:
            self.run_id = str(saved["run_id"])
            self.references = dict(saved["references"])
            self.obs = self._restore(saved)  # first: a checkpoint that does not fit changes no file
            prune_parts(slates, saved["log_parts"]) if slates.exists() else None
            self.episode_log.truncate(int(saved["global_step"]))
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
        tables = self.config.to_dict()
        if self.catalog is not None:
            tables["catalog"] = self.catalog.record()
        text = dumps_toml(tables)
        if resume and config_path.is_file():
            saved_config = config_from_dict(read_toml(config_path), str(config_path))
            if saved_config.catalog:
                # the catalog the run started on, by absolute path (older runs stored it as
                # given; catalog.json records where that resolved to)
                recorded = self._recorded_catalog_source() or str(
                    Path(saved_config.catalog).resolve())
                # runs written before env.num_items / env.dim were dropped for catalog files
                env_kwargs = {key: value for key, value in saved_config.env_kwargs.items()
                              if key not in ("num_items", "dim")}
                saved_config = dataclasses.replace(saved_config, catalog=recorded,
                                                   env_kwargs=env_kwargs)
            if saved_config != self.config:
                diff = config_diff(saved_config, self.config)
                raise CheckpointError(f"{self.run_dir}: --resume needs the run's own config; "
                                      f"differs in {diff}")
            if self.ckpt_path.is_file():
                return read_run_checkpoint(self.ckpt_path)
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

        return ItemCatalog.read(self.config.catalog,
                                embedding_cols=self.config.embedding_cols or None,
                                id_col=self.config.id_col)

    def _recorded_catalog_source(self) -> str | None:
        path = self.run_dir / "catalog.json"
        return read_catalog_info(path).get("source") if path.is_file() else None

    def _check_resume_catalog(self) -> None:
        """Resume: the catalog must be the run's own, by path and by content (catalog.json)."""
        path = self.run_dir / "catalog.json"
        if not path.is_file():
            return
        info = read_catalog_info(path)
        if self.catalog is None:
            return  # generated items: checked against representations_sha256 below
        if info.get("source") and str(info["source"]) != self.config.catalog:
            raise CheckpointError(f"{self.run_dir}: --resume needs the run's catalog "
                                  f"{info['source']}, got {self.config.catalog}")
        if self.catalog.sha256 != info["sha256"]:
            raise CheckpointError(
                f"{self.config.catalog}: catalog changed since the run started (sha256 "
                f"{self.catalog.sha256[:12]} != {path.name} {str(info['sha256'])[:12]}); "
                f"--resume needs the catalog the run was trained on")

    def _write_catalog_files(self) -> tuple[np.ndarray | None, str]:
        """representations.npy, item_ids.npy, catalog.json (discrete envs); index version."""
        reps = self.spec.representations
        if reps is None:
            return None, ""
        if self.resuming and (self.run_dir / "catalog.json").is_file():
            return self._check_catalog_files(reps)
        if self.catalog is not None:
            item_ids = np.asarray(self.catalog.item_ids, dtype=np.int64)
            info = {"source": str(Path(self.config.catalog).resolve()),
                    "sha256": self.catalog.sha256,
                    "normalizer": self.catalog.normalizer.to_dict(),
                    "string_ids": self.catalog.string_ids is not None,
                    **self.catalog.read_options}
            if self.catalog.string_ids is not None:

                write_item_keys(self.run_dir / ITEM_KEYS_FILE, self.catalog.string_ids)
                info["item_keys_file"] = ITEM_KEYS_FILE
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

    def _check_catalog_files(self, reps: np.ndarray) -> tuple[np.ndarray, str]:
        """Resume: the run's catalog files must describe these representations (not rewritten)."""
        path = self.run_dir / "catalog.json"
        info = read_catalog_info(path)
        recorded = info.get("representations_sha256")
        if (int(info["num_items"]), int(info["dim"])) != tuple(reps.shape) or (
                recorded and recorded != sha256_arrays(reps)):
            raise CheckpointError(
                f"{path}: the run was trained on {info['num_items']} items of dimension "
                f"{info['dim']} (representations sha256 {str(recorded)[:12]}), this env has "
                f"{reps.shape[0]} of dimension {reps.shape[1]} (sha256 "
                f"{sha256_arrays(reps)[:12]}); --resume needs the run's catalog")
        item_ids = load_npy(self.run_dir / "item_ids.npy")
        return np.asarray(item_ids, dtype=np.int64), str(info["sha256"])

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
        discrete = self.spec.discrete  # continuous envs: no slate, candidates, propensities
        candidates = decision.candidate_ids if discrete and decision is not None else None
        scores = None if candidates is None else np.asarray(decision.candidate_scores)
        cascade = None
        if not discrete:
            slate_pscore = pscore_item_position = None
        elif slate_pscore is not None:
            slate_pscore = np.asarray(slate_pscore, dtype=np.float64)
            cascade = self._pscore_cascade(decision, actions, slate_pscore)
        self.writer.write(decision_rows(
            rows=np.flatnonzero(valid),
            run_id=self.run_id, policy_version=f"{self.run_id}@{self.global_step}",
            index_version=self.index_version,
            episode_id=episode_ids, step=steps, env_index=np.arange(len(valid)),
            timestamp=np.datetime64(int(time.time() * 1e6), "us"),
            state=obs, reward=rewards, terminated=terminated, truncated=truncated,
            clicks=step_clicks(info, len(valid), self.spec.slate_size),
            epsilon=epsilon, query_noise=query_noise,
            item_ids=self.item_ids, item_keys=self.key_map,
            slate=actions if discrete else None, candidates=candidates,
            candidate_scores=scores, slate_pscore=slate_pscore,
            pscore_item_position=(None if pscore_item_position is None
                                  else np.asarray(pscore_item_position)),
            pscore_cascade=cascade))

    def _pscore_cascade(self, decision: Any, actions: np.ndarray,
                        slate_pscore: np.ndarray) -> np.ndarray | None:
        """P(slate[:j+1]) of each logged slate (B, m) for the ``pscore_cascade`` column.

        Warm-up slates are uniform; an agent's epsilon-mixing slate is recomputed from its
        logged candidates and scores with the pool whose whole-slate probability reproduces
        ``slate_pscore`` (the DQN oracle always draws from the catalog, the others from
        ``exploration_pool``). None -- a null column, never a made-up number -- if neither does.
        """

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

        out["random_return"] = rollout_returns(env, random_policy, episodes, seed)
        reference = reference_policy(env, self.spec)
        if reference is not None:
            name, policy = reference
            out["reference"] = name
            out["reference_return"] = rollout_returns(env, policy, episodes, seed)
        elif "MineWorld" in self.config.env_id:
            out["reference_return"] = planner_return(self.config, episodes, seed)
            out["reference"] = "planner" if out["reference_return"] is not None else None
        env.close()
        return out

    def evaluate(self) -> float:
        """Mean return of ``eval_episodes`` greedy episodes on the eval env (logged)."""
        n = self.eval_env.num_envs
        ids = self.next_episode + np.arange(n)  # each sub-env's current episode id
        self.next_episode += n
        rows: list[dict[str, Any]] = []
        diagnostics = self._diagnostics()
        queries: list[np.ndarray] = []  # the greedy queries, for the index's recall@1

        def on_step(step: RolloutStep) -> None:
            decision = step.output
            if decision.queries is not None:
                queries.append(np.asarray(decision.queries)[step.active])
            if diagnostics is not None:
                diagnostics.observe(step.obs, decision.candidate_ids, decision.candidate_scores,
                                    decision.queries, step.active)
            self._log(step.obs, decision, decision.actions, step.rewards, step.terminated,
                      step.truncated, step.info, step.active, ids, step.lengths,
                      decision.epsilon, decision.query_noise, decision.slate_pscore,
                      decision.pscore_item_position)

        def on_episode(i: int, ret: float, length: int) -> None:
            rows.append(self._episode_row(int(ids[i]), ret, length, True))
            ids[i] = self.next_episode
            self.next_episode += 1

        seed = self.config.seed + EVAL_SEED_OFFSET + 7919 * self.eval_count
        returns = rollout(
            self.eval_env, lambda obs: self.agent.act(obs, explore=False, step=self.global_step),
            self.config.eval_episodes, seed=seed,
            actions_of=lambda decision: decision.actions, on_step=on_step,
            on_episode=on_episode)
        self.episode_log.append(rows)
        self.eval_count += 1
        mean = float(np.mean(returns))
        entry: dict[str, Any] = {"global_step": self.global_step, "return": mean}
        reference = self._eval_reference(seed)
        if reference is not None:
            entry["reference_return"] = reference
        if diagnostics is not None:
            entry["diagnostics"] = diagnostics.summary()
        recall = self._retrieval_recall(queries)
        if recall is not None:
            entry["retrieval_recall_at_1"] = recall
        self.eval_history.append(entry)
        return mean

    def _retrieval_recall(self, queries: list[np.ndarray]) -> float | None:
        """recall@1 of an approximate training index (``agent.index_kind`` hnsw / ivf) on
        this evaluation's queries against the exact search; None for an exact index."""
        retriever = getattr(getattr(self.agent, "core", None), "retriever", None)
        if retriever is None or not queries or not self.spec.discrete:
            return None
        return retriever.recall_at_1(np.concatenate(queries), seed=self.eval_count)

    def _eval_reference(self, seed: int) -> float | None:
        """The reference policy's (RecSim: best item's) mean return on this evaluation's own
        users: the same seed and episode count as the agent's greedy episodes, so a single
        evaluation reads as a share of the best item without the noise of the user draw
        (users differ between evaluations, and the run's ``reference_return`` is measured on
        users of its own). None when the env has no reference policy or references are off
        (``reference_episodes = 0``)."""
        if self.config.reference_episodes == 0:
            return None
        reference = reference_policy(self.eval_env, self.spec)
        if reference is None:
            return None
        return rollout_returns(self.eval_env, reference[1], self.config.eval_episodes, seed)

    def _diagnostics(self) -> RetrievalDiagnostics | None:
        """Retrieval diagnostics for this evaluation, when the eval env knows item values."""
        values = item_value_function(self.eval_env)
        if values is None or not self.spec.discrete or not self.config.diagnostics:
            return None
        low, high = self.spec.query_bounds()
        learner = getattr(getattr(self.agent, "core", self.agent), "selection", None)
        teacher = None
        if learner is not None and hasattr(learner, "q"):
            with torch.no_grad():  # the catalog's side once per evaluation
                scorer = learner.q.catalog_scorer(torch.from_numpy(self.spec.representations))

            def teacher(states: np.ndarray) -> np.ndarray:
                with torch.no_grad():
                    state = torch.as_tensor(states, dtype=torch.float32).reshape(
                        len(states), -1)
                    return scorer(state).argmax(dim=1).numpy()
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
            "global_rngs": global_rng_states(),
            "env_state": env_state(self.env),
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
            save_checkpoint(tmp, state)
        if self.config.keep_checkpoints:
            keep_copy(self.ckpt_path, self.run_dir / f"checkpoint-{self.global_step}.pt")

    def _restore(self, saved: dict[str, Any]) -> np.ndarray:
        """Load a checkpoint's state into this trainer; returns the obs to act on."""
        path = self.ckpt_path
        self.global_step = int(saved["global_step"])
        self.vector_step = int(saved["vector_step"])
        load_into(path, "agent", self.agent, saved["agent"])
        load_into(path, "replay", self.buffer, saved["replay"])
        if "candidates" in self.buffer.missing:  # a checkpoint from before they were stored
            filled = len(self.buffer)
            self.buffer.candidates[:filled] = self.agent.stored_candidates(
                self.buffer.queries[:filled])
        load_into(path, "rng", BitGeneratorState(self.rng), saved["rng"])
        load_into(path, "global_rngs", GlobalRngs(), saved["global_rngs"])
        self.next_episode = int(saved["next_episode"])
        self.episodes_done = int(saved["episodes_done"])
        self.eval_count = int(saved["eval_count"])
        self.eval_history = list(saved["eval_history"])
        self.recent_returns.extend(saved["recent_returns"])
        self.updates = int(saved["updates"])
        if saved["env_state"] is not None:
            load_into(path, "env_state", EnvState(self.env), saved["env_state"])
            self.episode_ids = np.asarray(saved["episode_ids"]).copy()
            self.episode_returns = np.asarray(saved["episode_returns"]).copy()
            self.episode_lengths = np.asarray(saved["episode_lengths"]).copy()
            return np.asarray(saved["obs"]).copy()
        # The env does not expose its state: episodes in flight restart (same remaining
        # schedule).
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
                last = self.vector_step >= total
                if (config.eval_every and before // config.eval_every
                        != after // config.eval_every) or (last and (
                        not self.eval_history
                        or self.eval_history[-1]["global_step"] != self.global_step)):
                    with stage("evaluate"):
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
            with stage("act"):
                decision = self.agent.act(obs, explore=True, step=self.global_step)
            actions = decision.actions
            slate_pscore, item_pscore = decision.slate_pscore, decision.pscore_item_position
            queries = decision.queries
            epsilon, query_noise = float(decision.epsilon), float(decision.query_noise)
        if queries is None and self.buffer.queries is not None:
            # warm-up: the query that "retrieved" a random item is its representation
            queries = self._random_queries(actions)
        candidates = None
        if self.buffer.candidates is not None:
            candidates = (decision.candidate_ids if decision is not None
                          else self.agent.stored_candidates(queries))
        with stage("env_step"):
            next_obs, final_obs, rewards, terminated, truncated, info = self.stepper.step(actions)
        with stage("log"):
            self._log(obs, decision, actions, rewards, terminated, truncated, info,
                      np.ones(config.num_envs, dtype=bool), self.episode_ids,
                      self.episode_lengths, epsilon, query_noise, slate_pscore, item_pscore)
        with stage("replay/add"):
            self.buffer.add(obs, actions, rewards, final_obs, terminated, queries=queries,
                            candidates=candidates)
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
                with stage("replay/sample"):
                    batch = self.buffer.sample(batch_size, self.rng)
                with stage("update"):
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
            "final_eval_reference_return": (self.eval_history[-1].get("reference_return")
                                            if self.eval_history else None),
            "best_eval_return": best["return"] if best else None,
            "retrieval_recall_at_1": (self.eval_history[-1].get("retrieval_recall_at_1")
                                      if self.eval_history else None),
            "best_eval_step": best["global_step"] if best else None,
            "eval_history": self.eval_history,
            "recent_train_return": (float(np.mean(self.recent_returns))
                                    if self.recent_returns else None),
            "wall_time_s": getattr(self, "wall_time", None),
            "steps_per_second": getattr(self, "steps_per_second", None),
            "versions": package_versions(),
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
        if t.eval_history and t.eval_history[-1].get("retrieval_recall_at_1") is not None:
            ev += f" (index recall@1 {t.eval_history[-1]['retrieval_recall_at_1']:.3f})"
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
