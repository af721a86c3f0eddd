"""Gradient steps of the agents' networks: freezing a module for an actor loss taken through
it, one optimiser step (backward, clipping, step; timed by the stage clock) and the Adam
every network uses."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch
from torch import nn

from flair_rec.profiling import stage


@contextlib.contextmanager
def frozen(module: nn.Module) -> Iterator[None]:
    """Temporarily stop gradients into ``module`` (an actor loss through a critic)."""
    flags = [p.requires_grad for p in module.parameters()]
    for p in module.parameters():
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p, flag in zip(module.parameters(), flags, strict=True):
            p.requires_grad_(flag)


def clip_and_step(optimizer: torch.optim.Optimizer, loss: torch.Tensor, params: list,
                  max_norm: float, *, name: str = "update/other") -> None:
    """zero_grad, backward, optional global-norm clipping, step; timed as the stages
    ``{name}/backward`` and ``{name}/optimiser`` (``flair_rec.profiling``)."""
    optimizer.zero_grad(set_to_none=True)
    with stage(f"{name}/backward"):
        loss.backward()
    with stage(f"{name}/optimiser"):
        if max_norm > 0:
            nn.utils.clip_grad_norm_(params, max_norm, foreach=True)
        optimizer.step()


def adam(params, lr: float) -> torch.optim.Optimizer:  # noqa: ANN001 - parameters
    """Adam with the fused CPU kernel: the same update as the default per-tensor loop, ~3x
    faster on the k-member weights (it was ~10% of a FLAIR update)."""
    return torch.optim.Adam(params, lr=lr, fused=True)


__all__ = ["adam", "clip_and_step", "frozen"]
