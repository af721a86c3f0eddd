"""Acting and the selection update of an agent whose actor emits queries (``RetrievalCore``).

Acting (discrete): queries ``(B, q, D)`` -> candidates ``(B, k)`` (1-NN of each query,
or the k nearest items of one query for the k-NN baselines) -> selection scores ``(B, k)``
-> ε-mixing slate by ``flair_rec.propensity.sample_slates``, with the propensities of the
whole slate, of each item at its position and of each prefix (``pscore_cascade``). They are
exact unless Gaussian query noise was added (then ``None``, docs/propensities.md).
Continuous envs: the candidates are the queries themselves, the executed action is the
arg-max candidate (or, with probability ε, a uniform one); no propensities.

Selection Q TD target::

    y = r + gamma * (1 - d) * max_{a' in A'(s')} Q_sel_targ(s', c_a')

with ``A'(s')`` the candidates retrieved by the agent's *target* actors at ``s'``. The
same ``y`` is what FLAIR's cascaded critics regress. For slates (m > 1) the selection Q
scores single items; each slate item is trained towards the slate's ``y`` (the reward of
the slate is shared by its items -- simple and unbiased for which slate was good, at the
price of not crediting the clicked position).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from flair_rec.agents.retriever import CandidateRetriever
from flair_rec.agents.selection import SelectionLearner
from flair_rec.errors import ConfigError
from flair_rec.profiling import stage
from flair_rec.propensity import sample_slates
from flair_rec.replay import Batch
from flair_rec.spec import (
    EPSILON_OPTIONS,
    OBS_ENCODER_OPTIONS,
    QUERY_NOISE_OPTIONS,
    RETRIEVAL_OPTIONS,
    AgentConfig,
    Decision,
    EnvSpec,
)
from flair_rec.utils import linear_schedule


def slate_decision(candidate_ids: np.ndarray, candidate_scores: np.ndarray, *, spec: EnvSpec,
                   epsilon: float, pool: str, rng: np.random.Generator, exact: bool = True,
                   queries: np.ndarray | None = None, query_noise: float = 0.0) -> Decision:
    """The ε-mixing slate over ``candidate_ids (B, k)`` / ``candidate_scores (B, k)`` drawn
    from ``pool``, as a Decision with the sample's propensities: of the slate, of each item
    at its position and of each prefix (``pscore_cascade``). ``exact`` False (query noise, a
    fresh search): the candidates were random given the state, so none."""
    sample = sample_slates(candidate_ids, candidate_scores, m=spec.slate_size, epsilon=epsilon,
                           pool=pool, num_items=spec.num_items, rng=rng)
    return Decision(actions=sample.slate, queries=queries, candidate_ids=candidate_ids,
                    candidate_scores=candidate_scores,
                    slate_pscore=sample.slate_pscore if exact else None,
                    pscore_item_position=sample.pscore_item_position if exact else None,
                    pscore_cascade=sample.pscore_cascade if exact else None,
                    epsilon=epsilon, query_noise=query_noise)


class RetrievalCore:
    """Acting and the selection update for an agent whose actor emits queries.

    ``neighbours_per_query`` = 1: each query maps to its nearest item (FLAIR);
    ``> 1``: each query contributes its n nearest items (Wolpertinger k-NN baselines; in
    continuous envs, the query plus n-1 Gaussian samples around it).
    """

    OPTIONS = ("k", *QUERY_NOISE_OPTIONS, *EPSILON_OPTIONS, *RETRIEVAL_OPTIONS,
               *OBS_ENCODER_OPTIONS)
    """The AgentConfig fields acting through the core reads: k candidates, the query noise,
    ε-mixing, the training index, the selection Q's observation encoder (an agent built on
    the core declares ``*RetrievalCore.OPTIONS``)."""

    def __init__(self, spec: EnvSpec, config: AgentConfig, *, rng: np.random.Generator,
                 neighbours_per_query: int = 1) -> None:
        if spec.discrete and config.k < spec.slate_size:
            raise ConfigError(
                f"agent.k={config.k} must be >= the slate size m={spec.slate_size}"
            )
        self.spec = spec
        self.config = config
        self.rng = rng
        self.neighbours_per_query = neighbours_per_query
        self.selection = SelectionLearner(spec, config)
        self.retriever = CandidateRetriever(spec, config) if spec.discrete else None
        low, high = spec.query_bounds()
        self.low, self.high = low, high  # (D,) float32

    # -------------------------------------------------------------- schedules

    def query_noise(self, step: int) -> float:
        c = self.config
        return linear_schedule(c.query_noise_start, c.query_noise_end, c.query_noise_decay, step)

    def epsilon(self, step: int) -> float:
        c = self.config
        return linear_schedule(c.epsilon_start, c.epsilon_end, c.epsilon_decay, step)

    # -------------------------------------------------------------- candidates

    def candidates(self, queries: np.ndarray, *, noise_rng: np.random.Generator | None = None
                   ) -> tuple[np.ndarray | None, np.ndarray]:
        """Queries ``(B, q, D)`` -> (candidate positions ``(B, k)`` or None, candidate
        representations ``(B, k, D)`` as numpy)."""
        n = self.neighbours_per_query
        if self.retriever is not None:
            positions = self.retriever.retrieve(queries, n)
            return positions, self.spec.representations[positions]
        if n == 1:
            return None, queries
        # continuous k-NN baseline: the query and n-1 Gaussian samples around it
        rng = noise_rng or self.rng
        scale = 0.1 * (self.high - self.low)
        samples = queries[:, :, None, :] + rng.normal(
            0.0, 1.0, size=(*queries.shape[:2], n - 1, queries.shape[2])) * scale
        samples = np.clip(samples, self.low, self.high).astype(np.float32)
        stacked = np.concatenate([queries[:, :, None, :], samples], axis=2)
        return None, stacked.reshape(queries.shape[0], -1, queries.shape[2])

    @property
    def bootstraps(self) -> bool:
        """Whether TD targets look at the next state (gamma > 0): with gamma = 0 the target is
        the reward, and neither the target actors nor a next-state retrieval need to run."""
        return self.config.gamma != 0.0

    @torch.no_grad()
    def next_state_target(self, rewards: torch.Tensor, terminated: torch.Tensor,
                          next_state: torch.Tensor, next_queries: torch.Tensor | None
                          ) -> torch.Tensor:
        """TD target ``(B,)`` over the candidates retrieved from ``next_queries (B, q, D)``
        (None allowed when not ``bootstraps``)."""
        if not self.bootstraps:  # a bandit target: no next-state retrieval to pay for
            return rewards.to(torch.float32)
        _, items = self.candidates(next_queries.numpy())
        items_t = torch.as_tensor(items, dtype=torch.float32)
        return self.selection.td_target(rewards, terminated, next_state, items_t)

    @torch.no_grad()
    def td_target(self, batch: Batch, next_state: torch.Tensor,
                  target_queries: Callable[[], torch.Tensor], *, draws: bool = False
                  ) -> torch.Tensor:
        """The TD target ``(B,)`` of ``batch``. ``target_queries()`` gives the target actors'
        queries at ``next_state`` ``(B, q, D)``; it runs only when the target bootstraps, or
        when ``draws`` (it takes random numbers, TD3's target smoothing: later updates
        depend on the generator's state, so it draws as it always did)."""
        next_queries = target_queries() if self.bootstraps or draws else None
        return self.next_state_target(batch.rewards, batch.terminated, next_state,
                                      next_queries)

    def stored_candidates(self, queries: np.ndarray) -> np.ndarray | None:
        """Candidate positions ``(B, k)`` of stored queries ``(B, q, D)``, as acting retrieves
        them: what the replay buffer keeps for transitions the agent did not act on (the
        random warm-up, logged decisions, an older checkpoint). None in continuous envs."""
        positions, _ = self.candidates(np.asarray(queries, dtype=np.float32))
        return positions

    def stored_items(self, queries: torch.Tensor, candidates: torch.Tensor | None
                     ) -> torch.Tensor:
        """Representations ``(B, k, D)`` of the candidates that stored ``queries (B, q, D)``
        retrieved: gathered from the replay buffer's ``candidates (B, k)`` when it keeps
        them, else searched again (the same search of the same queries: the same items)."""
        if candidates is not None:
            return self.retriever.items(candidates)
        _, items = self.candidates(queries.numpy())
        return torch.as_tensor(items)

    def action_items(self, actions: torch.Tensor) -> torch.Tensor:
        """Executed actions of a batch -> representations ``(B, m, D)`` the selection Q scores."""
        if self.retriever is not None:
            return self.retriever.items(actions.reshape(actions.shape[0], -1))
        return actions.reshape(actions.shape[0], 1, -1).to(torch.float32)

    # ------------------------------------------------------------------ acting

    def act_from_queries(self, state: torch.Tensor, queries: np.ndarray, *, explore: bool,
                         step: int, epsilon_mixing: bool = True) -> Decision:
        """Exploration noise, retrieval, scoring and selection for greedy ``queries``.
        ``epsilon_mixing=False``: the query noise is the only exploration (DDPG and TD3,
        whose one query is the action: there is nothing to mix over)."""
        noise = self.query_noise(step) if explore else 0.0
        epsilon = self.epsilon(step) if explore and epsilon_mixing else 0.0
        if noise > 0:
            jitter = self.rng.normal(0.0, 1.0, size=queries.shape) * noise * (self.high - self.low)
            queries = np.clip(queries + jitter, self.low, self.high).astype(np.float32)
        with stage("act/retrieve"):
            positions, items = self.candidates(queries)
        with stage("act/select"), torch.no_grad():
            scores = self.selection.q(state, torch.as_tensor(items, dtype=torch.float32))
        scores_np = scores.numpy().astype(np.float32)  # (B, k)
        batch = scores_np.shape[0]
        if positions is None:  # continuous: candidates are actions
            choice = scores_np.argmax(axis=1)
            if epsilon > 0:
                explore_rows = self.rng.random(batch) < epsilon
                uniform = self.rng.integers(0, scores_np.shape[1], size=batch)
                choice = np.where(explore_rows, uniform, choice)
            actions = items[np.arange(batch), choice].astype(np.float32)  # (B, A)
            return Decision(actions=actions, queries=queries, candidate_ids=None,
                            candidate_scores=scores_np, slate_pscore=None,
                            pscore_item_position=None, epsilon=epsilon, query_noise=noise)
        return slate_decision(positions, scores_np, spec=self.spec, epsilon=epsilon,
                              pool=self.config.exploration_pool, rng=self.rng,
                              exact=noise == 0.0, queries=queries, query_noise=noise)


__all__ = ["RetrievalCore", "slate_decision"]
