"""What a training run records as it goes: every decision (``DecisionRecorder``: the
``slates/`` decision log, training and evaluation alike) and every episode
(``EpisodeBook``: episode ids, running returns, the rows of ``episodes.parquet``); and the
uniformly random decisions of the warm-up and the random reference (``random_decision``),
whose propensities are computed once, where they are drawn.

Decision rows (docs/logs.md): ``slate_ids`` / ``candidate_ids`` are item ids (the run's
``item_ids[position]``), ``policy_version = f"{run_id}@{global_step}"``, ``index_version``
the catalog's sha256; propensities come with the decision (``Decision.slate_pscore``,
``pscore_item_position``, ``pscore_cascade``). Continuous envs log no slate, candidates nor
propensities.
"""

from __future__ import annotations

import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np

from flair_rec.logs import DecisionLogWriter, EpisodeLog, decision_rows
from flair_rec.propensity import uniform_prefix_probabilities
from flair_rec.spec import Decision, EnvSpec
from flair_rec.training.rollout import step_clicks


def random_decision(rng: np.random.Generator, spec: EnvSpec, batch: int) -> Decision:
    """Uniform actions for ``batch`` rows: an action box's uniform draw, or uniform slates of
    m distinct items with their exact propensities (``P(slate) = prod_j 1 / (N - j)``, each
    item at its position w.p. ``1/N``); ε = 1, no queries, no candidates."""
    if not spec.discrete:
        low = np.asarray(spec.action_low, dtype=np.float32)
        high = np.asarray(spec.action_high, dtype=np.float32)
        actions = rng.uniform(low, high, (batch, spec.action_dim)).astype(np.float32)
        return Decision(actions=actions, queries=None, candidate_ids=None,
                        candidate_scores=None, slate_pscore=None, pscore_item_position=None,
                        epsilon=1.0)
    n, m = spec.num_items, spec.slate_size
    if m == 1:
        actions = rng.integers(0, n, (batch, 1), dtype=np.int64)
    else:  # m distinct items per row
        actions = np.argsort(rng.random((batch, n)), axis=1)[:, :m].astype(np.int64)
    return Decision(actions=actions, queries=None, candidate_ids=None, candidate_scores=None,
                    slate_pscore=np.full(batch, float(np.prod(1.0 / (n - np.arange(m))))),
                    pscore_item_position=np.full((batch, m), 1.0 / n),
                    pscore_cascade=uniform_prefix_probabilities(n, m, batch), epsilon=1.0)


class DecisionRecorder:
    """Writes the decisions of a run to ``RUN/slates/`` (nothing when ``enabled`` is False)."""

    def __init__(self, directory: str | Path, *, spec: EnvSpec, run_id: str,
                 index_version: str, item_ids: np.ndarray | None, key_map: Any = None,
                 rows_per_part: int, start_part: int = 0, enabled: bool = True) -> None:
        self.spec = spec
        self.run_id, self.index_version = run_id, index_version
        self.item_ids, self.key_map = item_ids, key_map
        self.writer = (DecisionLogWriter(directory, rows_per_part=rows_per_part,
                                         start_part=start_part) if enabled else None)

    def record(self, decision: Decision, *, obs: np.ndarray, rewards: np.ndarray,
               terminated: np.ndarray, truncated: np.ndarray, info: dict, valid: np.ndarray,
               episode_ids: np.ndarray, steps: np.ndarray, global_step: int) -> None:
        """The ``valid`` rows of one vector step: ``decision`` acted on ``obs``."""
        if self.writer is None or not valid.any():
            return
        discrete = self.spec.discrete  # continuous envs: no slate, candidates, propensities
        candidates = decision.candidate_ids if discrete else None
        slate_pscore = pscore_item_position = cascade = None
        if discrete and decision.slate_pscore is not None:
            slate_pscore = np.asarray(decision.slate_pscore, dtype=np.float64)
            pscore_item_position = np.asarray(decision.pscore_item_position)
            cascade = decision.pscore_cascade
        self.writer.write(decision_rows(
            rows=np.flatnonzero(valid),
            run_id=self.run_id, policy_version=f"{self.run_id}@{global_step}",
            index_version=self.index_version,
            episode_id=episode_ids, step=steps, env_index=np.arange(len(valid)),
            timestamp=np.datetime64(int(time.time() * 1e6), "us"),
            state=obs, reward=rewards, terminated=terminated, truncated=truncated,
            clicks=step_clicks(info, len(valid), self.spec.slate_size),
            epsilon=float(decision.epsilon), query_noise=float(decision.query_noise),
            item_ids=self.item_ids, item_keys=self.key_map,
            slate=decision.actions if discrete else None, candidates=candidates,
            candidate_scores=None if candidates is None else np.asarray(
                decision.candidate_scores),
            slate_pscore=slate_pscore, pscore_item_position=pscore_item_position,
            pscore_cascade=cascade))

    def close_part(self) -> list[str]:
        """Close the open part (a checkpoint); every closed part of the log."""
        if self.writer is None:
            return []
        self.writer.close_part()
        return list(self.writer.parts)

    def close(self) -> None:
        """The run finished: the log is complete."""
        if self.writer is not None:
            self.writer.close()


class EpisodeBook:
    """Episode ids (training and evaluation episodes share one counter), the training
    sub-envs' running returns and lengths, and the rows of ``episodes.parquet``."""

    def __init__(self, num_envs: int, log: EpisodeLog, *, run_id: str, config: Any) -> None:
        self.log = log
        self.fields = {"run_id": run_id, "agent": config.agent, "env": config.env,
                       "seed": config.seed}
        self.next_episode = num_envs
        self.ids = np.arange(num_envs, dtype=np.int64)
        self.returns = np.zeros(num_envs)
        self.lengths = np.zeros(num_envs, dtype=np.int64)
        self.done = 0
        self.recent: deque[float] = deque(maxlen=50)

    def new_ids(self, count: int) -> np.ndarray:
        """``count`` fresh episode ids (an evaluation's sub-envs, a restart)."""
        ids = self.next_episode + np.arange(count, dtype=np.int64)
        self.next_episode += count
        return ids

    def row(self, episode: int, ret: float, length: int, *, is_eval: bool,
            global_step: int) -> dict:
        return {**self.fields, "global_step": global_step, "episode": episode,
                "return": float(ret), "length": int(length), "eval": is_eval,
                "wall_time": time.time()}

    def step(self, rewards: np.ndarray, done: np.ndarray, global_step: int) -> None:
        """One training vector step: add its rewards; log and restart the finished episodes."""
        self.returns += rewards
        self.lengths += 1
        rows = []
        for i in np.flatnonzero(done):
            rows.append(self.row(int(self.ids[i]), self.returns[i], self.lengths[i],
                                 is_eval=False, global_step=global_step))
            self.recent.append(float(self.returns[i]))
            self.done += 1
            self.returns[i] = 0.0
            self.lengths[i] = 0
            self.ids[i] = self.next_episode
            self.next_episode += 1
        if rows:
            self.log.append(rows)

    def restore(self, saved: dict[str, Any], *, env_restored: bool) -> None:
        """A checkpoint's counters; ``env_restored`` False: the episodes in flight restart
        (new ids, zero returns)."""
        self.next_episode = int(saved["next_episode"])
        self.done = int(saved["episodes_done"])
        self.recent.extend(saved["recent_returns"])
        if env_restored:
            self.ids = np.asarray(saved["episode_ids"]).copy()
            self.returns = np.asarray(saved["episode_returns"]).copy()
            self.lengths = np.asarray(saved["episode_lengths"]).copy()
        else:
            self.ids = self.new_ids(len(self.ids))


__all__ = ["DecisionRecorder", "EpisodeBook", "random_decision"]
