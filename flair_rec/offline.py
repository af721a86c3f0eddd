"""Training from logged decisions: ``flair-rec train --logs DIR --catalog items.parquet``.

No simulator: the decision log (docs/logs.md) becomes the replay buffer and the agent
learns from it alone (docs/training.md "Training from logs").

1. :func:`read_transitions`: every logged decision -> one transition ``(s, a, r, s', d)``.
   Decisions are grouped into episodes (``session_id`` where the log has one, else
   ``(run_id, episode_id)``) and ordered by ``step`` (then ``timestamp``); the next state
   of a decision is the state of the next decision of its episode. An episode of one
   decision is a bandit transition (``d = 1``). The last decision of a longer episode is
   terminal when the log says ``terminated`` (or says nothing, as a served session that
   ended); when it was truncated (a time limit) or cut (a log that stops mid-episode) its
   next state was never logged, and it is dropped (as D4RL's ``qlearning_dataset`` drops
   time-outs). A gap in ``step`` ends a transition chain the same way.
2. :class:`OfflineTrainer`: the replay buffer holds exactly those transitions (the query
   of a logged item is its representation, as for warm-up decisions online), and
   ``steps`` gradient updates of the agent sample it, each with the offline safeguard of
   ``agent.offline_safeguard`` (``FlairAgent.update(batch, offline=True)``). The run
   folder is a normal one (``config.toml``, ``checkpoint.pt``, the catalog files,
   ``summary.json``) plus ``offline.json``, the log it learnt from.

Bad input (a log missing a column, an empty log, item ids not in the catalog, states of
different lengths) is a one-line :class:`LogError` naming the log, the column and the row,
raised before the run folder is touched.
"""

from __future__ import annotations

import json
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from flair_rec.agents import make_agent
from flair_rec.config import TrainConfig
from flair_rec.errors import ConfigError, LogError
from flair_rec.evaluation.log_columns import RowProblem, list_matrix
from flair_rec.logs import open_decisions
from flair_rec.registry import offline_agents
from flair_rec.replay import ReplayBuffer
from flair_rec.spec import AgentConfig, EnvSpec
from flair_rec.threads import configure_threads
from flair_rec.training.recorder import EpisodeBook
from flair_rec.training.run_folder import build_agent_config, recorded_catalog_config
from flair_rec.training.run_writer import RunWriter, checkpoint_state, read_catalog, run_summary
from flair_rec.utils import atomic_write_json, seed_everything

OFFLINE_FILE = "offline.json"
HOLDOUT_DIR = "holdout"  # the held-out decisions, a decision log inside the run folder
HOLDOUT_ESTIMATORS = ("ips", "snips", "dr")
COLUMNS = ("run_id", "episode_id", "step", "timestamp", "state", "slate_ids", "slate_keys",
           "reward", "terminated", "truncated", "session_id")


@dataclass
class LoggedTransitions:
    """The transitions of a decision log, in log order of their decisions."""

    obs: np.ndarray
    """``(n, S)`` float32 logged states."""
    actions: np.ndarray
    """``(n, m)`` int64 catalog positions of the logged slates."""
    rewards: np.ndarray
    """``(n,)`` float32."""
    next_obs: np.ndarray
    """``(n, S)`` float32: the next decision's state (the own state where ``terminated``)."""
    terminated: np.ndarray
    """``(n,)`` float32, 1.0 where no value follows (episode end, bandit decision)."""
    stats: dict[str, int]
    """decisions, held_out, episodes, transitions, sequential, terminal, bandit, dropped."""
    held_out_rows: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    """Row numbers (in the log) of the decisions held out of training (``holdout``)."""


def read_transitions(log_dir: str | Path, catalog: Any, *,
                     holdout: float = 0.0, seed: int = 0) -> LoggedTransitions:
    """The decision log in ``log_dir`` as transitions over ``catalog`` (an ``ItemCatalog``);
    with ``holdout`` > 0 the decisions of that share of episodes are left out
    (:func:`holdout_rows`, in ``stats['held_out_rows']``)."""

    log_dir = Path(log_dir)
    dataset = open_decisions(log_dir)  # refuses a missing folder, no parts, missing columns
    table = dataset.to_table(columns=list(COLUMNS)).combine_chunks()
    n = table.num_rows
    if n == 0:
        raise LogError(f"{log_dir}: decision log has no decisions")
    batch = table.to_batches()[0]
    held = np.zeros(0, dtype=np.int64)
    if holdout > 0:
        held = holdout_rows(batch, holdout, seed)
        if len(held) == 0 or len(held) == n:
            raise LogError(f"{log_dir}: --holdout {holdout} leaves "
                           f"{'no' if len(held) == 0 else 'every'} decision out "
                           f"({len(np.unique(_episode_keys(batch)))} episodes); give a "
                           f"share that splits them")
        # the checks first, on the whole log, so that a message names the row of the log
        _transitions(log_dir, catalog, batch)
        train = np.ones(n, dtype=bool)
        train[held] = False
        batch = batch.filter(pa.array(train))
    transitions = _transitions(log_dir, catalog, batch)
    transitions.stats.update(decisions=n, held_out=int(len(held)))
    transitions.held_out_rows = held
    return transitions


def _episode_keys(batch: pa.RecordBatch) -> np.ndarray:
    """Each decision's episode as one int64 code: its ``session_id`` where the log has one,
    else its ``(run_id, episode_id)``. (n,)"""
    session = _codes(batch.column("session_id"))
    run = _codes(batch.column("run_id"))
    episode = pc.fill_null(batch.column("episode_id"), -1).to_numpy(zero_copy_only=False)
    in_session = session >= 0
    keys = np.stack([in_session.astype(np.int64), np.where(in_session, session, run),
                     np.where(in_session, -1, episode)], axis=1)
    return np.unique(keys, axis=0, return_inverse=True)[1].reshape(-1)


def holdout_rows(batch: pa.RecordBatch, share: float, seed: int) -> np.ndarray:
    """The rows of ``share`` of the log's episodes, drawn with ``seed`` (whole episodes, so no
    transition crosses the split): sorted row numbers. Episode ``e`` (in order of its key) is
    held out when a seeded uniform for it is below ``share``; at least one episode is, when
    the log has two or more."""
    codes = _episode_keys(batch)
    count = int(codes.max()) + 1
    uniforms = np.random.default_rng([int(seed), 29]).random(count)
    held = uniforms < share
    if not held.any() and count > 1:
        held[np.argmin(uniforms)] = True
    return np.flatnonzero(held[codes]).astype(np.int64)


def _transitions(log_dir: Path, catalog: Any, batch: pa.RecordBatch) -> LoggedTransitions:
    """Transitions of the decisions of ``batch`` (rows in messages: rows of ``batch``)."""
    n = batch.num_rows
    rows = np.arange(n)
    try:
        states = list_matrix(batch, "state", np.float32, rows)
        slate_ids = list_matrix(batch, "slate_ids", np.int64, rows)
    except RowProblem as exc:
        raise LogError(f"{log_dir}: {exc.template.format(row=exc.row)}") from None
    bad = ~np.isfinite(states).all(axis=1)
    if bad.any():
        raise LogError(f"{log_dir}: column 'state' row {int(np.argmax(bad))} has NaN or "
                       f"infinite values")
    reward = pc.fill_null(batch.column("reward"), np.nan).to_numpy(zero_copy_only=False)
    bad = ~np.isfinite(reward)
    if bad.any():
        row = int(np.argmax(bad))
        raise LogError(f"{log_dir}: column 'reward' row {row} is "
                       f"{'null' if batch.column('reward')[row].as_py() is None else reward[row]}"
                       f"; training needs the reward of every decision (join served logs with "
                       f"their feedback first: flair-rec logs join)")
    actions = _catalog_positions(log_dir, catalog, slate_ids, batch)
    order, next_row, done, stats = _episodes(log_dir, batch)
    keep = done | (next_row >= 0)
    index = order[keep]  # sorted rows that are transitions, back to log order below
    successor = next_row[keep]
    terminal = done[keep]
    back = np.argsort(index, kind="stable")
    index, successor, terminal = index[back], successor[back], terminal[back]
    next_obs = np.where(terminal[:, None], states[index], states[np.maximum(successor, 0)])
    stats.update(decisions=n, transitions=int(len(index)))
    return LoggedTransitions(obs=states[index], actions=actions[index],
                             rewards=reward[index].astype(np.float32), next_obs=next_obs,
                             terminated=terminal.astype(np.float32), stats=stats)


def _catalog_positions(log_dir: Path, catalog: Any, slate_ids: np.ndarray,
                       batch: pa.RecordBatch) -> np.ndarray:
    """Logged item ids ``(n, m)`` -> catalog positions; LogError naming the first stranger."""
    known = np.isin(slate_ids, np.asarray(catalog.item_ids, dtype=np.int64))
    source = catalog.source
    if not known.all():
        row, col = np.argwhere(~known)[0]
        raise LogError(f"{log_dir}: column 'slate_ids' row {int(row)} holds item id "
                       f"{int(slate_ids[row, col])}, which is not in the catalog {source} "
                       f"({int((~known).sum())} logged items are not)")
    positions = catalog.positions(slate_ids)
    keys = catalog.item_keys
    column = batch.column("slate_keys")
    if keys is not None and column.null_count < len(column):
        logged = column.to_pylist()
        for row, values in enumerate(logged):
            if values is None:
                continue
            want = [str(k) for k in keys[positions[row]]]
            if list(values) != want:
                raise LogError(f"{log_dir}: column 'slate_keys' row {row} holds {values!r} for "
                               f"item ids {slate_ids[row].tolist()}, which are {want!r} in the "
                               f"catalog (log and catalog come from different catalogs)")
    return positions


def _codes(column: pa.Array) -> np.ndarray:
    """A string column -> int codes, -1 for null."""
    encoded = pc.dictionary_encode(column)
    return pc.fill_null(encoded.indices, -1).to_numpy(zero_copy_only=False).astype(np.int64)


def _flag(column: pa.Array) -> np.ndarray:
    """A nullable bool column -> int8: 1 true, 0 false, -1 null."""
    values = pc.fill_null(column.cast(pa.int8()), -1)
    return values.to_numpy(zero_copy_only=False).astype(np.int8)


def _episodes(log_dir: Path, batch: pa.RecordBatch
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, int]]:
    """Decision order by episode and step, each sorted row's successor row (-1: none) and
    whether it is terminal; rows neither are dropped."""
    n = batch.num_rows
    session = _codes(batch.column("session_id"))
    run = _codes(batch.column("run_id"))
    episode = pc.fill_null(batch.column("episode_id"), -1).to_numpy(zero_copy_only=False)
    step = pc.fill_null(batch.column("step"), 0).to_numpy(zero_copy_only=False).astype(np.int64)
    stamp = pc.fill_null(batch.column("timestamp").cast(pa.int64()), 0).to_numpy(
        zero_copy_only=False)
    in_session = session >= 0
    group_a = np.where(in_session, session, run)  # a session, or the run of an episode
    group_b = np.where(in_session, -1, episode)
    order = np.lexsort((np.arange(n), stamp, step, group_b, group_a, in_session))
    a, b, s = group_a[order], group_b[order], step[order]
    sessions = in_session[order]
    same = np.zeros(n, dtype=bool)  # sorted row i and i+1 are in one episode
    same[:-1] = (a[1:] == a[:-1]) & (b[1:] == b[:-1]) & (sessions[1:] == sessions[:-1])
    repeated = same[:-1] & ~sessions[:-1] & (s[1:] == s[:-1])
    if repeated.any():
        i = int(np.argmax(repeated))
        first, second = sorted((int(order[i]), int(order[i + 1])))
        raise LogError(f"{log_dir}: rows {first} and {second} are both step {int(s[i])} of "
                       f"episode {int(b[i])} of run {batch.column('run_id')[order[i]].as_py()!r}"
                       f"; one log folder must not hold the same episode twice (collect "
                       f"into separate folders, or give the episodes distinct ids)")
    consecutive = np.zeros(n, dtype=bool)
    consecutive[:-1] = same[:-1] & (sessions[:-1] | (s[1:] == s[:-1] + 1))
    starts = np.concatenate([[True], ~same[:-1]])
    episode_of = np.cumsum(starts) - 1  # (n,) episode number of each sorted row
    sizes = np.bincount(episode_of)
    single = sizes[episode_of] == 1
    terminated = _flag(batch.column("terminated"))[order]
    said_end = terminated == 1
    unknown_end = (terminated == -1) & ~same  # nothing follows and the log does not say
    next_row = np.where(consecutive & ~said_end, np.roll(order, -1), -1)
    done = said_end | single | (unknown_end & (next_row < 0))
    sequential = int((next_row >= 0).sum())
    bandit = int(single.sum())
    terminal = int((done & ~single).sum())
    dropped = n - sequential - int(done.sum())
    stats = {"episodes": int(len(sizes)), "sequential": sequential, "terminal": terminal,
             "bandit": bandit, "dropped": dropped}
    return order, next_row, done, stats


# ----------------------------------------------------------------------------- the trainer

class OfflineTrainer:
    """``steps`` updates of the agent on the transitions of a decision log, in ``run_dir``:
    the offline loop.

    It writes its run folder with the online loop's writer (``config.toml``, the catalog
    files, ``checkpoint.pt``, ``summary.json``; ``flair_rec.training.run_writer``), so the
    folder loads, exports and evaluates like any run; there is no env, so no evaluation
    episodes and no reference returns (``flair-rec evaluate`` and ``collect`` measure the
    result)."""

    def __init__(self, config: TrainConfig, run_dir: str | Path, logs: str | Path, *,
                 holdout: float = 0.0) -> None:
        if config.agent not in offline_agents():
            raise ConfigError(f"agent {config.agent!r}: training from logs supports "
                              f"{', '.join(offline_agents())}")
        if not config.catalog:
            raise ConfigError("training from logs needs the catalog the logged item ids "
                              "come from (--catalog items.parquet)")
        self.config = config = recorded_catalog_config(config)
        self.run_dir = Path(run_dir)
        self.logs = Path(logs)
        self.agent_config = build_agent_config(AgentConfig, config)
        if "twin" in self.agent_config.td3 and "cql" in self.agent_config.offline_safeguard:
            raise ConfigError(f"agent.td3 'twin' with agent.offline_safeguard "
                              f"{self.agent_config.offline_safeguard!r}: the twin has no "
                              f"conservative penalty; use offline_safeguard 'bc' or drop 'twin'")
        if not 0.0 <= holdout < 1.0:
            raise ConfigError(f"--holdout {holdout}: the held-out share is in [0, 1)")
        self.holdout = float(holdout)
        self.folder = RunWriter(config, self.run_dir, read_catalog(config))
        catalog = self.folder.catalog
        # before any file is written
        self.transitions = read_transitions(self.logs, catalog, holdout=self.holdout,
                                            seed=config.seed)
        obs, actions = self.transitions.obs, self.transitions.actions
        self.spec = EnvSpec(obs_shape=(obs.shape[1],), discrete=True,
                            representations=catalog.representations,
                            action_dim=int(catalog.dim), slate_size=int(actions.shape[1]))
        self.folder.prepare(resume=False)

        configure_threads(torch_threads=config.threads, faiss_threads=1)
        seed_everything(config.seed)
        self.rng = np.random.default_rng(config.seed)
        self.agent = make_agent(config.agent, spec=self.spec, config=self.agent_config,
                                seed=config.seed)
        candidate_shape = getattr(self.agent, "candidate_shape", None)
        self.buffer = ReplayBuffer(len(obs), self.spec.obs_shape, self.spec.action_shape,
                                   self.spec.action_dtype, query_shape=self.agent.query_shape,
                                   candidate_shape=candidate_shape)
        queries = self._logged_queries(actions)
        self.buffer.add(obs, actions, self.transitions.rewards, self.transitions.next_obs,
                        self.transitions.terminated, queries=queries,
                        candidates=(None if candidate_shape is None
                                    else self.agent.stored_candidates(queries)))
        self.folder.write_catalog_files(self.spec.representations, resuming=False)
        atomic_write_json(self.run_dir / OFFLINE_FILE, {
            "logs": str(self.logs.resolve()), **self.transitions.stats, "holdout": self.holdout,
            "safeguard": self.agent_config.offline_safeguard,
            "cql_alpha": self.agent_config.cql_alpha, "bc_alpha": self.agent_config.bc_alpha})

        self.global_step = self.updates = 0
        self.last_metrics: dict[str, float] = {}
        self.run_id = f"{self.run_dir.name}-{uuid.uuid4().hex[:8]}"
        self.episodes = EpisodeBook(0, self.folder.episode_log, run_id=self.run_id,
                                    config=config)  # no episodes: the checkpoint's empty ones
        self.eval_history: list[dict[str, Any]] = []
        self.recent_returns = self.episodes.recent
        self.references = {"random_return": None, "reference_return": None, "reference": None}
        self._write_summary(final=False)

    def _logged_queries(self, actions: np.ndarray) -> np.ndarray:
        """The query that "retrieved" a logged slate: each slot holds slate item ``i mod m``'s
        representation (for m = 1 the warm-up convention of online training). (n, k, D)"""
        k = self.buffer.query_shape[0]
        slots = np.arange(k) % actions.shape[1]
        return self.spec.representations[actions[:, slots]]

    def run(self) -> dict[str, Any]:
        """``steps`` updates (checkpoints every ``checkpoint_every``); returns the summary."""
        config = self.config
        batch_size = self.agent_config.batch_size
        start = self._start = time.perf_counter()
        for update in range(1, config.steps + 1):
            batch = self.buffer.sample(batch_size, self.rng)
            self.last_metrics = self.agent.update(batch, offline=True)
            self.updates = self.global_step = update
            if config.checkpoint_every and update % config.checkpoint_every == 0:
                self.checkpoint()
        if not config.checkpoint_every or config.steps % config.checkpoint_every:
            self.checkpoint()
        self.wall_time = time.perf_counter() - start
        self.steps_per_second = config.steps / max(self.wall_time, 1e-9)
        return self._write_summary(final=True)

    def checkpoint(self) -> None:
        """``checkpoint.pt``: the online loop's layout with no env, episodes nor log."""
        self.folder.save_checkpoint(checkpoint_state(
            config=self.config, run_id=self.run_id, spec=self.spec, agent=self.agent,
            replay=self.buffer, rng=self.rng, env_state=None,
            obs=np.zeros((0, *self.spec.obs_shape), dtype=np.float32), episodes=self.episodes,
            global_step=self.global_step, vector_step=0, updates=self.updates, eval_count=0,
            eval_history=[], log_parts=[], references=self.references,
            wall_time_s=time.perf_counter() - self._start), self.global_step)

    def _write_summary(self, *, final: bool) -> dict[str, Any]:
        summary = run_summary(
            run_id=self.run_id, config=self.config, final=final, global_step=self.global_step,
            episodes=0, updates=self.updates, references=self.references, eval_history=[],
            recent_returns=(), wall_time=getattr(self, "wall_time", None),
            steps_per_second=getattr(self, "steps_per_second", None))
        summary.update(episodes=self.transitions.stats["episodes"],
                       offline={"logs": str(self.logs), **self.transitions.stats,
                                "safeguard": self.agent_config.offline_safeguard},
                       losses=dict(self.last_metrics))
        return self.folder.write_summary(summary)

    def evaluate_held_out(self, estimators: tuple[str, ...] = HOLDOUT_ESTIMATORS):
        """Off-policy estimates of the trained policy on the held-out decisions, which are
        written to ``RUN/holdout/`` first (so ``flair-rec evaluate --logs RUN/holdout --policy
        RUN`` gives the same numbers); None without a holdout. Stored in ``summary.json``
        (``holdout``)."""
        from flair_rec.evaluation.streaming import EvaluationConfig, evaluate_log
        from flair_rec.evaluation.targets import RunTarget
        from flair_rec.logs import DecisionLogWriter

        rows = self.transitions.held_out_rows
        if not len(rows):
            return None
        held = open_decisions(self.logs).to_table().take(pa.array(rows))
        with DecisionLogWriter(self.run_dir / HOLDOUT_DIR, start_part=0) as writer:
            writer.write(held)
        config = EvaluationConfig(estimators=estimators, skip_missing_pscore=True,
                                  seed=self.config.seed)
        report = evaluate_log(self.run_dir / HOLDOUT_DIR, RunTarget(self.run_dir), config)
        summary = json.loads((self.run_dir / "summary.json").read_text())
        summary["holdout"] = {"share": self.holdout, "decisions": report.num_decisions,
                              "skipped": report.num_skipped, **{
                                  name: est.to_dict() for name, est in report.estimates.items()}}
        atomic_write_json(self.run_dir / "summary.json", summary)
        return report

    def close(self) -> None:
        """Nothing to close: no envs, no decision log."""


def train_offline(config: TrainConfig, run_dir: str | Path, logs: str | Path, *,
                  holdout: float = 0.0) -> dict[str, Any]:
    """Train ``config``'s agent from the decision log ``logs`` (leaving ``holdout`` of its
    episodes out, then estimating the policy on them); returns the summary."""
    trainer = OfflineTrainer(config, run_dir, logs, holdout=holdout)
    summary = trainer.run()
    if trainer.evaluate_held_out() is not None:
        summary = json.loads((trainer.run_dir / "summary.json").read_text())
    return summary


__all__ = ["LoggedTransitions", "OfflineTrainer", "holdout_rows", "read_transitions",
           "train_offline"]
