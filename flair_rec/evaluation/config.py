"""The settings of one offline evaluation (:class:`EvaluationConfig`)."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class EvaluationConfig:
    """Settings of one offline evaluation."""

    estimators: tuple[str, ...] = ("ips", "snips", "dm", "dr")
    """Estimators to compute (``ips, snips, dm, dr, sndr, switch-dr, dros, iips, rips,
    cascade-dr``; ``sips`` = ips)."""
    estimator_params: dict[str, dict[str, float]] = field(default_factory=dict)
    """Tuning parameters by estimator, e.g. ``{"switch-dr": {"lambda": 10.0}}``."""
    bootstrap: int = 0
    """Poisson bootstrap replicates for the confidence intervals (0: normal intervals)."""
    skip_missing_pscore: bool = False
    """Skip rows with missing / zero propensities instead of refusing the log."""
    batch_size: int = 65_536
    """Decisions per record batch (the target policy runs on a whole batch at once)."""
    reservoir_size: int = 50_000
    """Decisions in the uniform sample the reward models are fitted on."""
    ridge_l2: float = 1e-3
    """Ridge penalty of the reward models, relative to the mean diagonal of X^T X."""
    seed: int = 0
    """Seed of the bootstrap and reservoir draws."""
