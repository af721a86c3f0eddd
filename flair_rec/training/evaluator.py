"""Measuring a run: the random-policy and reference returns of its env (once, on users of
their own) and its evaluations (greedy episodes on a separate eval env, each with the
reference on the same users, the retrieval diagnostics and the training index's recall).

What an env offers to measure against it declares itself (``flair_rec.envs.capabilities``):
RecSim a best-item policy and every item's value, MineWorld its optimal planner, Reacher
nothing (its runs have a random return only).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from flair_rec.config import TrainConfig
from flair_rec.diagnostics import RetrievalDiagnostics
from flair_rec.envs.capabilities import capabilities
from flair_rec.spec import EnvSpec
from flair_rec.training.recorder import DecisionRecorder, EpisodeBook, random_decision
from flair_rec.training.rollout import RolloutStep, make_envs, rollout, rollout_returns

EVAL_SEED_OFFSET = 1_000_003
REFERENCE_SEED_OFFSET = 2_000_003
EVAL_SEED_STRIDE = 7919
"""Evaluation n's users are seeded ``seed + EVAL_SEED_OFFSET + EVAL_SEED_STRIDE * n``."""


def measure_references(config: TrainConfig, spec: EnvSpec, catalog: Any = None
                       ) -> dict[str, float | str | None]:
    """Random-policy and reference (best item / planner) returns of this env."""
    episodes = config.reference_episodes
    out: dict[str, Any] = {"random_return": None, "reference_return": None, "reference": None}
    if episodes == 0:
        return out
    seed = config.seed + REFERENCE_SEED_OFFSET
    env = make_envs(config, min(config.eval_envs, episodes), seed, catalog)
    rng = np.random.default_rng(seed)
    out["random_return"] = rollout_returns(
        env, lambda obs: random_decision(rng, spec, len(obs)).actions, episodes, seed)
    reference = capabilities(env).reference()
    if reference is not None:
        out["reference"] = reference.name
        if reference.policy is not None:
            out["reference_return"] = rollout_returns(env, reference.policy, episodes, seed)
        else:
            out["reference_return"] = float(np.mean(
                [reference.episode_return(seed + episode) for episode in range(episodes)]))
    env.close()
    return out


def gap_closed(final: float | None, random_return: float | None,
               reference_return: float | None) -> float | None:
    """Percentage of the random -> reference gap closed by ``final`` (None if undefined)."""
    if final is None or random_return is None or reference_return is None:
        return None
    if not math.isfinite(reference_return - random_return) or reference_return <= random_return:
        return None
    return 100.0 * (final - random_return) / (reference_return - random_return)


class Evaluator:
    """The evaluations of one run: ``eval_episodes`` greedy episodes each, on an eval env
    seeded apart from training; ``history`` holds one entry per evaluation."""

    def __init__(self, config: TrainConfig, catalog: Any = None) -> None:
        self.config = config
        self.env = make_envs(config, min(config.eval_envs, config.eval_episodes),
                             config.seed + EVAL_SEED_OFFSET, catalog)
        self.count = 0
        self.history: list[dict[str, Any]] = []

    def restore(self, saved: dict[str, Any]) -> None:
        self.count = int(saved["eval_count"])
        self.history = list(saved["eval_history"])

    def evaluate(self, agent: Any, *, global_step: int, episodes: EpisodeBook,
                 recorder: DecisionRecorder) -> float:
        """Mean return of the greedy episodes (logged, decisions and episodes)."""
        spec = agent.spec
        ids = episodes.new_ids(self.env.num_envs)  # each sub-env's current episode id
        rows: list[dict[str, Any]] = []
        diagnostics = self._diagnostics(agent)
        queries: list[np.ndarray] = []  # the greedy queries, for the index's recall@1

        def on_step(step: RolloutStep) -> None:
            decision = step.output
            if decision.queries is not None:
                queries.append(np.asarray(decision.queries)[step.active])
            if diagnostics is not None:
                diagnostics.observe(step.obs, decision.candidate_ids, decision.candidate_scores,
                                    decision.queries, step.active)
            recorder.record(decision, obs=step.obs, rewards=step.rewards,
                            terminated=step.terminated, truncated=step.truncated, info=step.info,
                            valid=step.active, episode_ids=ids, steps=step.lengths,
                            global_step=global_step)

        def on_episode(i: int, ret: float, length: int) -> None:
            rows.append(episodes.row(int(ids[i]), ret, length, is_eval=True,
                                     global_step=global_step))
            ids[i] = episodes.new_ids(1)[0]

        seed = self.config.seed + EVAL_SEED_OFFSET + EVAL_SEED_STRIDE * self.count
        returns = rollout(self.env, lambda obs: agent.act(obs, explore=False, step=global_step),
                          self.config.eval_episodes, seed=seed,
                          actions_of=lambda decision: decision.actions, on_step=on_step,
                          on_episode=on_episode)
        episodes.log.append(rows)
        self.count += 1
        mean = float(np.mean(returns))
        entry: dict[str, Any] = {"global_step": global_step, "return": mean}
        reference = self._reference_return(seed)
        if reference is not None:
            entry["reference_return"] = reference
        if diagnostics is not None:
            entry["diagnostics"] = diagnostics.summary()
        recall = self._retrieval_recall(agent, spec, queries)
        if recall is not None:
            entry["retrieval_recall_at_1"] = recall
        self.history.append(entry)
        return mean

    def _reference_return(self, seed: int) -> float | None:
        """The reference policy's (RecSim: best item's) mean return on this evaluation's own
        users: the same seed and episode count as the agent's greedy episodes, so a single
        evaluation reads as a share of the best item without the noise of the user draw
        (users differ between evaluations, and the run's ``reference_return`` is measured on
        users of its own). None when the env has no reference policy or references are off
        (``reference_episodes = 0``)."""
        if self.config.reference_episodes == 0:
            return None
        reference = capabilities(self.env).reference()
        if reference is None or reference.policy is None:
            return None
        return rollout_returns(self.env, reference.policy, self.config.eval_episodes, seed)

    def _retrieval_recall(self, agent: Any, spec: EnvSpec,
                          queries: list[np.ndarray]) -> float | None:
        """recall@1 of an approximate training index (``agent.index_kind`` hnsw / ivf) on
        this evaluation's queries against the exact search; None for an exact index."""
        retriever = getattr(getattr(agent, "core", None), "retriever", None)
        if retriever is None or not queries or not spec.discrete:
            return None
        # up to 1 024 queries; fewer over large catalogs (each costs an exact scan of it)
        limit = min(1024, max(256, 256_000_000 // spec.num_items))
        return retriever.recall_at_1(np.concatenate(queries), limit=limit, seed=self.count)

    def _diagnostics(self, agent: Any) -> RetrievalDiagnostics | None:
        """Retrieval diagnostics for this evaluation, when the eval env knows item values."""
        spec = agent.spec
        values = capabilities(self.env).item_values()
        if values is None or not spec.discrete or not self.config.diagnostics:
            return None
        low, high = spec.query_bounds()
        learner = getattr(getattr(agent, "core", agent), "selection", None)
        teacher = None
        if learner is not None and hasattr(learner, "q"):
            with torch.no_grad():  # the catalog's side once per evaluation
                scorer = learner.q.catalog_scorer(torch.from_numpy(spec.representations))

            def teacher(states: np.ndarray) -> np.ndarray:
                with torch.no_grad():
                    state = torch.as_tensor(states, dtype=torch.float32).reshape(
                        len(states), -1)
                    return scorer(state).argmax(dim=1).numpy()
        return RetrievalDiagnostics(values, low, high, teacher, num_items=spec.num_items)

    def close(self) -> None:
        self.env.close()


__all__ = ["EVAL_SEED_OFFSET", "EVAL_SEED_STRIDE", "REFERENCE_SEED_OFFSET", "Evaluator",
           "gap_closed", "measure_references"]
