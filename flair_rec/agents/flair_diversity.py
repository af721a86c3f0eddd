"""FLAIR with a diversity reward on the candidate list.

The actors' objective of ``flair`` plus ``lambda`` (``agent.diversity_weight``, default 0.1)
times the diversity of the list the k actors propose: the summed actor loss becomes

    sum_i L_i  -  lambda * mean_b mean_{i<j} |q_i - q_j|_2

with ``L_i`` FLAIR's loss of actor i and ``q_1..q_k`` the k queries of a batch row (the
current actors' cascade, each query carrying its own actor's gradient). The term is the
mean pairwise L2 distance, in representation units: the same measure as the evaluation's
``intra_list_diversity`` of the candidates (``flair_rec/evaluation/metrics.py``), taken at
the queries because the 1-NN retrieval of the candidates has no gradient. The repository's
docs do not give the paper's exact form of the diversity term; this is the documented
default of the task (mean pairwise L2 of the queries). Its gradient pushes every pair of
queries apart along the line joining them (an equal and opposite unit push), so it
spreads the list; the critics and the selection Q are FLAIR's, unchanged. Metric:
``charts/query_diversity`` (the term's value before weighting).
"""

from __future__ import annotations

import torch

from flair_rec.agents.flair import FlairAgent


def query_diversity(queries: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """Mean pairwise L2 distance of each row's queries: ``(B, k, D)`` -> ``(B,)`` (0 for
    k = 1). ``eps`` inside the square root keeps the gradient finite where two queries
    coincide."""
    k = queries.shape[1]
    if k < 2:
        return queries.new_zeros(queries.shape[0])
    left, right = torch.triu_indices(k, k, offset=1, device=queries.device)
    gaps = queries[:, left] - queries[:, right]  # (B, k(k-1)/2, D)
    return ((gaps**2).sum(dim=-1) + eps).sqrt().mean(dim=1)


class FlairDiversityAgent(FlairAgent):
    """FLAIR whose actors also maximise the mean pairwise distance of their k queries."""

    name = "flair-diversity"
    OPTIONS = (*FlairAgent.OPTIONS, "diversity_weight")
    OFFLINE_OPTIONS = ()  # training from logs is FLAIR's

    def extra_actor_loss(self, state: torch.Tensor, proposed: torch.Tensor,
                         metrics: dict[str, float]) -> torch.Tensor | float:
        diversity = query_diversity(proposed).mean()
        metrics["charts/query_diversity"] = float(diversity.detach())
        if self.config.diversity_weight == 0:
            return 0.0
        return -self.config.diversity_weight * diversity
