"""DQN oracle: the selection Q-network scores the *whole* catalog (no retrieval).

An upper reference for retrieval agents in discrete envs: acting and the TD target
``y = r + gamma (1-d) max_{a in catalog} Q_targ(s', c_a)`` both score all N items (in
chunks of ``oracle_chunk``, the first layer split so the catalog part is computed once
per chunk; with ``selection_form = "two-tower"`` one matrix product of the state tower's
outputs with the item tower's, the fast oracle of the RecSim presets). Exploration is
ε-greedy over the catalog (ε-mixing with pool "catalog"), so every decision has exact
propensities. The k best-scored items are reported as the
decision's candidates.
"""

from __future__ import annotations

import numpy as np
import torch

from flair_rec.agents.base import AgentBase, flat_state
from flair_rec.agents.retrieval_core import slate_decision
from flair_rec.agents.selection import SelectionLearner
from flair_rec.replay import Batch
from flair_rec.spec import EPSILON_OPTIONS, OBS_ENCODER_OPTIONS, AgentConfig, Decision, EnvSpec
from flair_rec.utils import linear_schedule


class DQNOracleAgent(AgentBase):
    """Q-learning over every item of the catalog."""

    name = "dqn-oracle"
    ENVS = ("discrete",)  # it scores the catalog
    EXPORTS = False
    NOT_EXPORTED_BECAUSE = "it scores the whole catalog"
    OPTIONS = ("k", *EPSILON_OPTIONS, *OBS_ENCODER_OPTIONS, "oracle_chunk")
    PARTS = ("selection",)
    SELECTION = "selection.q"

    def __init__(self, *, spec: EnvSpec, config: AgentConfig, seed: int = 0) -> None:
        super().__init__(spec=spec, config=config, seed=seed)
        with torch.random.fork_rng():
            torch.manual_seed(seed)
            self.selection = SelectionLearner(spec, config)
        self.representations = torch.from_numpy(spec.representations)  # (N, D)
        # greedy slates only need the top max(k, m) items (see flair_rec.propensity)
        self.top = min(max(config.k, spec.slate_size), spec.num_items)

    def act(self, obs: np.ndarray, *, explore: bool, step: int = 0) -> Decision:
        c = self.config
        state = flat_state(obs, self.spec.state_dim)
        with torch.no_grad():
            scores = self.selection.q.score_catalog(state, self.representations,
                                                    c.oracle_chunk)  # (B, N)
            top_scores, top_ids = torch.topk(scores, self.top, dim=1)  # (B, top)
        epsilon = linear_schedule(c.epsilon_start, c.epsilon_end, c.epsilon_decay, step) \
            if explore else 0.0
        candidate_ids = top_ids.numpy().astype(np.int64)
        candidate_scores = top_scores.numpy().astype(np.float32)
        return slate_decision(candidate_ids, candidate_scores, spec=self.spec, epsilon=epsilon,
                              pool="catalog", rng=self.rng)

    def update(self, batch: Batch) -> dict[str, float]:
        state, next_state = self.states(batch)
        target = batch.rewards
        if self.config.gamma > 0:  # gamma 0 (a bandit target) needs no next-state scan
            with torch.no_grad():
                next_q = self.selection.q_target.score_catalog(
                    next_state, self.representations, self.config.oracle_chunk).max(dim=1).values
                target = batch.rewards + self.config.gamma * (1.0 - batch.terminated) * next_q
        items = self.representations[batch.actions.reshape(batch.actions.shape[0], -1)]
        self.updates += 1
        return self.selection.update(state, items, target)
