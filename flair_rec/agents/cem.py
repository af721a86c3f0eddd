"""CEM: cross-entropy-method action search over a learned critic (QT-Opt, Kalashnikov et al.
2018; the FLAIR paper's CEM baseline). No actor: every decision is a search.

The critic ``Q(s, a)`` is the selection Q-network (``selection_hidden``, ``selection_form``,
``lr``) with its polyak target, trained by TD on the executed action:
``y = r + gamma (1-d) max_a' Q_targ(s', a')``, the max found by the same search at ``s'``,
scored by ``Q_targ`` (gamma 0: ``y = r``, no search).

One search (``cem_search``), per state: a diagonal Gaussian; ``cem_iterations`` times: draw
``cem_samples`` actions from it, score them by Q, refit its mean and std to the
``cem_elites`` best. The best action scored in any round is the answer.

* Continuous (Reacher): the Gaussian starts at the action box's centre with std half its
  range; samples are clipped to the box. The final mean is scored too. Acting: the best
  action, plus (exploring) Gaussian noise of std ``query_noise x range`` clipped to the box,
  or with probability ε a uniform action from the box (QT-Opt's ε-greedy).
* Discrete (RecSim, MineWorld): the search runs in the item-representation space, starting
  at the representations' mean and std; each sample is mapped to its nearest item (the
  exact 1-NN search every retrieval agent uses, ``CandidateRetriever``) and scored by the
  selection Q *on that item*; the elites' items are what the Gaussian is refitted to. The
  ``k`` nearest items of the final mean are scored too. The candidate list is the ``k``
  best distinct items scored; the slate is ε-mixed over it by ``propensity.sample_slates``
  (``exploration_pool``), as every other agent's.

Search noise: exploring, fresh draws from the agent's RNG (the search explores too: the
candidates are random given the state, so the decision's propensity is not computable and is
``None``, as under query noise); greedy, one fixed bank of draws made at construction (part
of the state), so the greedy policy is a deterministic function of the state and its
propensities are exact (1 for the greedy slate).

No retrieval actor: ``retrieval_module()`` raises ``UsageError`` (nothing to export as
``actor.onnx``); ``selection_module()`` is the critic.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import numpy as np
import torch

from flair_rec.agents.base import AgentBase, flat_state
from flair_rec.agents.retrieval_core import RetrievalCore, slate_decision
from flair_rec.replay import Batch
from flair_rec.spec import (
    AgentConfig,
    Decision,
    EnvSpec,
)


class SearchResult(NamedTuple):
    """Everything one batched search scored: ``actions (B, n, D)``, their catalog
    ``positions (B, n)`` (None in continuous envs), ``scores (B, n)`` and the final
    Gaussian's ``mean (B, D)``."""

    actions: torch.Tensor
    positions: torch.Tensor | None
    scores: torch.Tensor
    mean: torch.Tensor


Project = Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor | None]]


@torch.no_grad()
def cem_search(score: Callable[[torch.Tensor], torch.Tensor], mean: torch.Tensor,
               std: torch.Tensor, draws: torch.Tensor, *, elites: int,
               project: Project) -> SearchResult:
    """The cross-entropy method, batched over B states.

    ``score(actions (B, n, D)) -> (B, n)``; ``mean``, ``std`` ``(B, D)`` the starting
    Gaussian; ``draws (I, N, D)`` (shared by every row) or ``(I, B, N, D)`` standard-normal
    draws, one block per iteration (I iterations of N samples); ``project(raw (B, N, D)) ->
    (actions (B, N, D), positions (B, N) | None)`` maps raw samples to what is scored (the
    box clip, or the nearest item). After each iteration the Gaussian is refitted (mean and
    population std) to the ``elites`` best-scored actions."""
    found_actions, found_positions, found_scores = [], [], []
    for block in draws:
        noise = block if draws.dim() == 4 else block[None]  # (B or 1, N, D)
        raw = mean[:, None, :] + std[:, None, :] * noise  # (B, N, D)
        actions, positions = project(raw)
        scores = score(actions)  # (B, N)
        top = torch.topk(scores, min(elites, scores.shape[1]), dim=1).indices  # (B, e)
        chosen = actions.gather(1, top[:, :, None].expand(-1, -1, actions.shape[2]))
        mean, std = chosen.mean(dim=1), chosen.std(dim=1, unbiased=False)
        found_actions.append(actions)
        found_scores.append(scores)
        if positions is not None:
            found_positions.append(positions)
    return SearchResult(torch.cat(found_actions, dim=1),
                        torch.cat(found_positions, dim=1) if found_positions else None,
                        torch.cat(found_scores, dim=1), mean)


def top_distinct(positions: torch.Tensor, scores: torch.Tensor, k: int
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``k`` best-scored distinct items of each row of ``positions (B, n)`` / ``scores
    (B, n)``, best first -> ``(B, k)`` positions and scores. A row with fewer than k
    distinct items repeats its best one (``sample_slates`` keeps one copy of a duplicate)."""
    order = torch.argsort(positions, dim=1, stable=True)
    sorted_positions, sorted_scores = positions.gather(1, order), scores.gather(1, order)
    repeated = torch.zeros_like(sorted_positions, dtype=torch.bool)
    repeated[:, 1:] = sorted_positions[:, 1:] == sorted_positions[:, :-1]
    sorted_scores = sorted_scores.masked_fill(repeated, float("-inf"))
    top = torch.topk(sorted_scores, min(k, positions.shape[1]), dim=1)
    ids, values = sorted_positions.gather(1, top.indices), top.values
    missing = torch.isneginf(values)
    ids = torch.where(missing, ids[:, :1], ids)
    values = torch.where(missing, values[:, :1], values)
    if ids.shape[1] < k:  # fewer scored than k: pad with the best
        pad = k - ids.shape[1]
        ids = torch.cat([ids, ids[:, :1].expand(-1, pad)], dim=1)
        values = torch.cat([values, values[:, :1].expand(-1, pad)], dim=1)
    return ids, values


class CEMAgent(AgentBase):
    """A TD-trained critic ``Q(s, a)`` and a cross-entropy-method search over it."""

    name = "cem"
    EXPORTS = False
    NOT_EXPORTED_BECAUSE = ("it searches its critic by the cross-entropy method at every "
                            "decision")
    OPTIONS = (*RetrievalCore.OPTIONS, "cem_samples", "cem_elites", "cem_iterations")
    PARTS = ("core.selection", "greedy_draws")

    def __init__(self, *, spec: EnvSpec, config: AgentConfig, seed: int = 0) -> None:
        super().__init__(spec=spec, config=config, seed=seed)
        dim = spec.action_dim
        with torch.random.fork_rng():
            torch.manual_seed(seed)
            self.core = RetrievalCore(spec, config, rng=self.rng)
            self.greedy_draws = torch.randn(config.cem_iterations, config.cem_samples, dim)
        low, high = spec.query_bounds()
        self.low, self.high = torch.from_numpy(low), torch.from_numpy(high)  # (D,)
        if spec.discrete:
            reps = torch.from_numpy(spec.representations)
            self.start_mean, self.start_std = reps.mean(dim=0), reps.std(dim=0, unbiased=False)
        else:
            self.start_mean, self.start_std = (self.low + self.high) / 2, (self.high - self.low) / 2

    @property
    def selection(self):  # noqa: ANN201 - the SelectionLearner (its q, q_target, optimiser)
        return self.core.selection

    # ------------------------------------------------------------------ search

    def _project(self, raw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Raw samples ``(B, N, D)`` -> what is scored: clipped to the action box
        (continuous), or each sample's nearest item and its representation (discrete)."""
        retriever = self.core.retriever
        if retriever is None:
            return torch.clamp(raw, self.low, self.high), None
        positions = torch.from_numpy(retriever.neighbours(raw.numpy(), 1))  # (B, N)
        return retriever.items(positions), positions

    def search(self, state: torch.Tensor, *, target: bool = False, fresh: bool = True
               ) -> SearchResult:
        """One CEM search for each state ``(B, S)`` scored by ``Q`` (``target``: ``Q_targ``);
        ``fresh``: new draws from the agent's RNG, else the fixed greedy bank. The final
        mean (continuous) or its k nearest items (discrete) are appended, scored."""
        c = self.config
        batch, dim = state.shape[0], self.spec.action_dim
        q = self.core.selection.q_target if target else self.core.selection.q
        if fresh:
            draws = torch.from_numpy(self.rng.standard_normal(
                (c.cem_iterations, batch, c.cem_samples, dim), dtype=np.float32))
        else:
            draws = self.greedy_draws

        def score(actions: torch.Tensor) -> torch.Tensor:
            return q(state, actions)

        found = cem_search(score, self.start_mean.expand(batch, -1),
                           self.start_std.expand(batch, -1), draws, elites=c.cem_elites,
                           project=self._project)
        with torch.no_grad():
            retriever = self.core.retriever
            if retriever is None:
                extra, extra_positions = self._project(found.mean[:, None, :])[0], None
            else:
                extra_positions = torch.from_numpy(retriever.neighbours(
                    found.mean[:, None, :].numpy(), c.k))  # (B, k)
                extra = retriever.items(extra_positions)
            extra_scores = score(extra)
        positions = None if extra_positions is None else torch.cat(
            [found.positions, extra_positions], dim=1)
        return SearchResult(torch.cat([found.actions, extra], dim=1), positions,
                            torch.cat([found.scores, extra_scores], dim=1), found.mean)

    # ------------------------------------------------------------------ acting

    def act(self, obs: np.ndarray, *, explore: bool, step: int = 0) -> Decision:
        state = flat_state(obs, self.spec.state_dim)  # (B, S)
        found = self.search(state, fresh=explore)
        epsilon = self.core.epsilon(step) if explore else 0.0
        batch = state.shape[0]
        if found.positions is None:  # continuous: act the best action found
            best = found.scores.argmax(dim=1)
            actions = found.actions[torch.arange(batch), best].numpy()  # (B, A)
            scores = found.scores[torch.arange(batch), best][:, None].numpy()  # (B, 1)
            noise = self.core.query_noise(step) if explore else 0.0
            low, high = self.core.low, self.core.high
            if noise > 0:
                actions = actions + self.rng.normal(0.0, 1.0, size=actions.shape) * noise * (
                    high - low)
            if epsilon > 0:
                uniform = self.rng.uniform(low, high, size=actions.shape)
                actions = np.where((self.rng.random(batch) < epsilon)[:, None], uniform, actions)
            actions = np.clip(actions, low, high).astype(np.float32)
            return Decision(actions=actions, queries=None, candidate_ids=None,
                            candidate_scores=scores.astype(np.float32), slate_pscore=None,
                            pscore_item_position=None, epsilon=epsilon, query_noise=noise)
        ids, scores = top_distinct(found.positions, found.scores, self.config.k)
        ids_np, scores_np = ids.numpy().astype(np.int64), scores.numpy().astype(np.float32)
        # exploring draws are fresh: the candidates are random given the state, not exact
        return slate_decision(ids_np, scores_np, spec=self.spec, epsilon=epsilon,
                              pool=self.config.exploration_pool, rng=self.rng,
                              exact=not explore)

    # ------------------------------------------------------------------ learning

    def update(self, batch: Batch) -> dict[str, float]:
        state = flat_state(batch.obs, self.spec.state_dim)
        target = batch.rewards.to(torch.float32)
        if self.config.gamma > 0:  # gamma 0 (a bandit target) needs no search at s'
            next_state = flat_state(batch.next_obs, self.spec.state_dim)
            found = self.search(next_state, target=True)
            best = found.scores.argmax(dim=1)
            best_actions = found.actions[torch.arange(len(best)), best][:, None]  # (B, 1, D)
            target = self.core.selection.td_target(batch.rewards, batch.terminated,
                                                   next_state, best_actions)
        metrics = self.core.selection.update(state, self.core.action_items(batch.actions), target)
        self.updates += 1
        return metrics
