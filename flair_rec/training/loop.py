"""The online training loop for every agent and env (docs/training.md).

Reads top to bottom: build the envs (native vector envs), the agent and the replay
buffer; measure the random-policy and reference returns; then for every vector step act
(uniformly random during the warm-up, else the exploring agent), step the envs, store the
transitions, log every decision, run ``updates_per_step`` updates, and on schedule
evaluate (no exploration, a separate eval vector env with its own seed) and checkpoint
(atomically). The parts it is composed of: the run folder's writer (``run_writer``), the
decision recorder and the episode book (``recorder``) and the evaluator (``evaluator``);
the offline loop (``flair_rec.offline``) uses the same writer.

Resume: the checkpoint holds the agent, the replay buffer, every RNG state, the training
vector env's state (as arrays, ``flair_rec.checkpoints.env_state``, so episodes in flight
continue exactly; where an env does not expose its state, its episodes in flight restart
from a reset seeded by ``(seed, global_step)``), the global step, the closed decision-log
parts and the episode counter. It is plain data and loads with
``torch.load(weights_only=True)``: nothing in a run folder is unpickled. ``resume=True``
first checks the run's config and catalog (absolute path and content hash,
``catalog.json``) and loads the checkpoint into the agent, the buffer and the envs, then
prunes decision-log parts and episode rows written after the checkpoint and runs the same
remaining schedule of vector steps, evaluations and checkpoints. A refused resume changes
no file of the run.
"""

from __future__ import annotations

import time
import uuid
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from flair_rec.agents import make_agent
from flair_rec.checkpoints import env_state
from flair_rec.config import TrainConfig
from flair_rec.profiling import stage
from flair_rec.replay import ReplayBuffer
from flair_rec.spec import AgentConfig, EnvSpec
from flair_rec.threads import configure_threads
from flair_rec.training.evaluator import (
    EVAL_SEED_OFFSET,
    REFERENCE_SEED_OFFSET,
    Evaluator,
    gap_closed,
    measure_references,
)
from flair_rec.training.recorder import DecisionRecorder, EpisodeBook, random_decision
from flair_rec.training.rollout import Stepper, make_envs
from flair_rec.training.run_folder import (
    BitGeneratorState,
    EnvState,
    GlobalRngs,
    build_agent_config,
    load_into,
    recorded_catalog_config,
)
from flair_rec.training.run_writer import RunWriter, checkpoint_state, read_catalog, run_summary
from flair_rec.utils import seed_everything


class Trainer:
    """One training run in ``run_dir`` (fresh or resumed): the online loop, composed of the
    run-folder writer, the decision recorder, the episode book and the evaluator."""

    def __init__(self, config: TrainConfig, run_dir: str | Path, *, resume: bool = False,
                 progress: bool = False) -> None:
        config = recorded_catalog_config(config)
        self.config = config
        self.run_dir = Path(run_dir)
        self.show_progress = progress
        # reads the catalog before the run folder is touched, then prepares it
        self.folder = RunWriter(config, self.run_dir, read_catalog(config))
        saved = self.folder.prepare(resume=resume)
        self.resuming = saved is not None

        configure_threads(torch_threads=config.threads, faiss_threads=1)
        seed_everything(config.seed)
        self.rng = np.random.default_rng(config.seed)
        catalog = self.folder.catalog
        self.env = make_envs(config, config.num_envs, config.seed, catalog)
        self.evaluator = Evaluator(config, catalog)
        self.spec = EnvSpec.from_env(self.env)
        self.agent_config = build_agent_config(AgentConfig, config)
        self.agent = make_agent(config.agent, spec=self.spec, config=self.agent_config,
                                seed=config.seed)
        self.buffer = ReplayBuffer(config.buffer_size, self.spec.obs_shape,
                                   self.spec.action_shape, self.spec.action_dtype,
                                   query_shape=getattr(self.agent, "query_shape", None),
                                   candidate_shape=getattr(self.agent, "candidate_shape", None))
        self.folder.write_catalog_files(self.spec.representations, resuming=self.resuming)

        self.global_step = self.vector_step = self.updates = 0
        self.wall_before = 0.0  # wall seconds of the segments before a resume
        self._segment_start = time.perf_counter()
        self.last_metrics: dict[str, float] = {}
        self.stepper = Stepper(self.env)
        self.run_id = (str(saved["run_id"]) if saved is not None
                       else f"{self.run_dir.name}-{uuid.uuid4().hex[:8]}")
        self.episodes = EpisodeBook(config.num_envs, self.folder.episode_log,
                                    run_id=self.run_id, config=config)
        if saved is not None:
            self.references = dict(saved["references"])
            self.obs = self._restore(saved)  # first: a checkpoint that does not fit changes no file
            self.folder.restart_logs(saved)
        else:
            self.references = measure_references(config, self.spec, catalog)
            self.obs, _ = self.env.reset(seed=config.seed)
        self.log_parts: list[str] = list(saved["log_parts"]) if saved is not None else []
        self.recorder = DecisionRecorder(
            self.run_dir / "slates", spec=self.spec, run_id=self.run_id,
            index_version=self.folder.index_version, item_ids=self.folder.item_ids,
            key_map=self.folder.key_map, rows_per_part=config.rows_per_part,
            start_part=len(self.log_parts), enabled=config.log_decisions)
        self._write_summary(final=False)

    @property
    def eval_history(self) -> list[dict[str, Any]]:
        return self.evaluator.history

    @property
    def recent_returns(self) -> deque[float]:
        return self.episodes.recent

    # ------------------------------------------------------------------ the loop

    def run(self, *, stop_after_vector_steps: int | None = None,
            on_step: Callable[[Trainer], None] | None = None) -> dict[str, Any]:
        """Run the remaining schedule; returns the summary (also written to summary.json)."""
        config = self.config
        total = config.vector_steps
        start_time = self._segment_start = time.perf_counter()
        start_step = self.global_step
        progress = _Progress(self, total) if self.show_progress else None
        try:
            while self.vector_step < total:
                if stop_after_vector_steps is not None and stop_after_vector_steps <= 0:
                    break
                self._vector_step()
                if stop_after_vector_steps is not None:
                    stop_after_vector_steps -= 1
                last = self.vector_step >= total
                if self._due(config.eval_every) or (last and (
                        not self.eval_history
                        or self.eval_history[-1]["global_step"] != self.global_step)):
                    with stage("evaluate"):
                        self.evaluate()
                if last or self._due(config.checkpoint_every):
                    self.checkpoint()
                if progress is not None:
                    progress.update(time.perf_counter() - start_time, start_step)
                if on_step is not None:
                    on_step(self)
        finally:
            if progress is not None:
                progress.close()
        segment = time.perf_counter() - start_time
        self.wall_time = self.wall_before + segment  # a resumed run: all its segments
        self.steps_per_second = (self.global_step - start_step) / max(segment, 1e-9)
        finished = self.vector_step >= total
        if finished:
            self.recorder.close()
        self.folder.episode_log.flush()
        return self._write_summary(final=finished)

    def _due(self, every: int) -> bool:
        """Whether the last vector step crossed a multiple of ``every`` env steps (0: never)."""
        before, after = self.global_step - self.config.num_envs, self.global_step
        return bool(every) and before // every != after // every

    def _vector_step(self) -> None:
        """Act (uniformly at random in the warm-up), step the envs, log, store, update."""
        config = self.config
        obs = self.obs
        warmup = self.global_step < config.warmup_steps
        if warmup:
            decision = random_decision(self.rng, self.spec, config.num_envs)
        else:
            with stage("act"):
                decision = self.agent.act(obs, explore=True, step=self.global_step)
        queries = decision.queries
        if queries is None and self.buffer.queries is not None:
            # warm-up: the query that "retrieved" a random item is its representation
            queries = self._random_queries(decision.actions)
        candidates = None
        if self.buffer.candidates is not None:
            candidates = (self.agent.stored_candidates(queries) if warmup
                          else decision.candidate_ids)
        with stage("env_step"):
            next_obs, final_obs, rewards, terminated, truncated, info = self.stepper.step(
                decision.actions)
        with stage("log"):
            self.recorder.record(decision, obs=obs, rewards=rewards, terminated=terminated,
                                 truncated=truncated, info=info,
                                 valid=np.ones(config.num_envs, dtype=bool),
                                 episode_ids=self.episodes.ids, steps=self.episodes.lengths,
                                 global_step=self.global_step)
        with stage("replay/add"):
            self.buffer.add(obs, decision.actions, rewards, final_obs, terminated,
                            queries=queries, candidates=candidates)
        self.vector_step += 1
        self.global_step = self.vector_step * config.num_envs
        self.episodes.step(rewards, terminated | truncated, self.global_step)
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

    def evaluate(self) -> float:
        """Mean return of ``eval_episodes`` greedy episodes on the eval env (logged)."""
        return self.evaluator.evaluate(self.agent, global_step=self.global_step,
                                       episodes=self.episodes, recorder=self.recorder)

    # ------------------------------------------------------------------ checkpoints

    def checkpoint(self) -> None:
        """Close the open log part, flush the episode log, write checkpoint.pt atomically."""
        if self.recorder.writer is not None:
            self.log_parts = self.recorder.close_part()
        self.folder.save_checkpoint(checkpoint_state(
            config=self.config, run_id=self.run_id, spec=self.spec, agent=self.agent,
            replay=self.buffer, rng=self.rng, env_state=env_state(self.env), obs=self.obs,
            episodes=self.episodes, global_step=self.global_step,
            vector_step=self.vector_step, updates=self.updates,
            eval_count=self.evaluator.count, eval_history=self.eval_history,
            log_parts=self.log_parts, references=self.references,
            wall_time_s=self.wall_before + time.perf_counter() - self._segment_start),
            self.global_step)

    def _restore(self, saved: dict[str, Any]) -> np.ndarray:
        """Load a checkpoint's state into this trainer; returns the obs to act on."""
        path = self.folder.checkpoint_path
        self.global_step = int(saved["global_step"])
        self.vector_step = int(saved["vector_step"])
        self.wall_before = float(saved.get("wall_time_s", 0.0))
        load_into(path, "agent", self.agent, saved["agent"])
        load_into(path, "replay", self.buffer, saved["replay"])
        if "candidates" in self.buffer.missing:  # a checkpoint from before they were stored
            filled = len(self.buffer)
            self.buffer.candidates[:filled] = self.agent.stored_candidates(
                self.buffer.queries[:filled])
        load_into(path, "rng", BitGeneratorState(self.rng), saved["rng"])
        load_into(path, "global_rngs", GlobalRngs(), saved["global_rngs"])
        self.evaluator.restore(saved)
        self.updates = int(saved["updates"])
        restored = saved["env_state"] is not None
        self.episodes.restore(saved, env_restored=restored)
        if restored:
            load_into(path, "env_state", EnvState(self.env), saved["env_state"])
            return np.asarray(saved["obs"]).copy()
        # The env does not expose its state: episodes in flight restart (same remaining
        # schedule).
        obs, _ = self.env.reset(seed=self.config.seed + self.global_step)
        return obs

    # ------------------------------------------------------------------ summary

    def _write_summary(self, *, final: bool) -> dict[str, Any]:
        return self.folder.write_summary(run_summary(
            run_id=self.run_id, config=self.config, final=final, global_step=self.global_step,
            episodes=self.episodes.done, updates=self.updates, references=self.references,
            eval_history=self.eval_history, recent_returns=self.recent_returns,
            wall_time=getattr(self, "wall_time", None),
            steps_per_second=getattr(self, "steps_per_second", None)))

    def close(self) -> None:
        """Close the envs."""
        self.env.close()
        self.evaluator.close()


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


__all__ = ["EVAL_SEED_OFFSET", "REFERENCE_SEED_OFFSET", "Trainer", "gap_closed", "train"]
