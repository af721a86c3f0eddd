"""A picture of retrieval (the FLAIR paper's qualitative figure): for one state, where an
agent's queries sit in the catalog, what they retrieve, what the selection Q picks, and
where the best items are.

:func:`snapshot` takes one run folder (its latest ``checkpoint.pt``) or one checkpoint file
of a run (``RUN/checkpoint-<step>.pt``, kept by ``keep_checkpoints = true``), rebuilds the
run's env, takes a seeded evaluation state (the first state of the env reset with ``seed``:
the same user for every run of one env config) and records the agent's greedy decision
for it: its queries, the candidates they retrieved, the selection Q's scores and pick, and
the env's exact expected reward of every item alone (RecSim's ``item_values``, the values
``flair_rec.diagnostics`` ranks), hence the top items of that state.

:func:`draw` projects the catalog's representations (what the agent retrieves over) onto
their first two principal components (numpy SVD of the centred representations:
deterministic, signs fixed) and the queries into the same plane, one panel per snapshot,
and writes the PNG atomically (matplotlib, Agg backend).

Imports torch (through ``flair_rec.training``); ``import flair_rec`` does not import it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from flair_rec.catalog import ItemCatalog
from flair_rec.diagnostics import item_value_function
from flair_rec.errors import CheckpointError, UsageError
from flair_rec.training import load_run, make_envs
from flair_rec.utils import atomic_path

AGENT_NAMES = {"flair": "FLAIR", "ddpg-knn": "DDPG k-NN", "ddpg2-knn": "DDPG2 k-NN",
               "dqn-oracle": "DQN oracle", "savo": "SAVO"}


@dataclass
class RetrievalSnapshot:
    """One agent's greedy decision for one state, with the env's exact item values."""

    source: Path
    """The run folder or checkpoint file it was taken from."""
    agent: str
    env_id: str
    global_step: int
    """Env steps of training behind the checkpoint."""
    state: np.ndarray
    """``(S,)`` float32 the state (RecSim: the user's interests)."""
    representations: np.ndarray
    """``(N, D)`` float32 what the agent retrieves over (row ``p`` = action position ``p``)."""
    values: np.ndarray
    """``(N,)`` float64 the exact expected reward of recommending each item alone."""
    queries: np.ndarray | None
    """``(q, D)`` float32 the agent's queries (FLAIR: k; DDPG k-NN: 1); None: DQN oracle."""
    candidates: np.ndarray
    """``(k,)`` int64 positions retrieved by the queries (FLAIR: query i's 1-NN)."""
    scores: np.ndarray
    """``(k,)`` float64 the selection Q's score of each candidate."""
    slate: np.ndarray
    """``(m,)`` int64 the greedy slate the selection Q picked (m = 1: one item)."""
    best: np.ndarray
    """``(top,)`` int64 the items of highest expected reward, best first."""
    neighbours_per_query: int = 1
    """Candidates per query: 1 for FLAIR, k for the k-NN baselines."""

    @property
    def name(self) -> str:
        return f"{AGENT_NAMES.get(self.agent, self.agent)} @ {self.global_step:,} steps"

    def facts(self) -> dict[str, float | int]:
        """The numbers a panel states: the pick's value against the best item's, its rank in
        the catalog, how many candidates are among the top items."""
        best_value = float(self.values[self.best[0]])
        picked = float(self.values[self.slate[0]])
        return {"picked_value": picked, "best_value": best_value,
                "picked_ratio": picked / best_value if best_value > 0 else float("nan"),
                "picked_rank": int(1 + (self.values > picked).sum()),
                "best_candidate_rank": int(1 + (self.values
                                                > self.values[self.candidates].max()).sum()),
                "candidates_in_top": int(np.isin(self.candidates, self.best).sum()),
                "distinct_candidates": int(len(np.unique(self.candidates)))}

    def summary(self) -> str:
        """One line: what the panel shows, in numbers."""
        f = self.facts()
        return (f"{self.source}: {self.name}: picked item position {int(self.slate[0])} "
                f"(value {f['picked_value']:.3f} = {f['picked_ratio']:.0%} of the best "
                f"{f['best_value']:.3f}, rank {f['picked_rank']}/{len(self.values)}); "
                f"{f['candidates_in_top']}/{len(self.candidates)} candidates in the top "
                f"{len(self.best)}, {f['distinct_candidates']} distinct")


def resolve_source(source: str | Path) -> tuple[Path, Path | None]:
    """A run folder -> (it, None: its latest checkpoint); a checkpoint file -> (its folder,
    it). CheckpointError naming the path when it is neither."""
    path = Path(source)
    if path.is_dir():
        return path, None
    if path.is_file():
        return path.parent, path
    raise CheckpointError(f"{path}: no such run folder or checkpoint file")


def snapshot(source: str | Path, *, seed: int = 0, top: int = 10) -> RetrievalSnapshot:
    """The agent of ``source`` (run folder or checkpoint file) deciding for the first state
    of its env reset with ``seed``. CheckpointError (one line, naming ``source``) when the
    run has no item catalog or its env does not know each item's expected reward."""
    if top < 1:
        raise UsageError(f"--top {top}: must be >= 1")
    run_dir, checkpoint = resolve_source(source)
    run = load_run(run_dir, checkpoint)
    config = run.config
    if not getattr(run.spec, "discrete", False) or run.representations is None:
        raise CheckpointError(f"{source}: a run of {config.env_id} has no item catalog; a "
                              "retrieval picture needs a catalog env (RecSim)")
    catalog = None
    if config.catalog:
        catalog = ItemCatalog.read(config.catalog, embedding_cols=config.embedding_cols or None,
                                   id_col=config.id_col)
    env = make_envs(config, 1, seed, catalog)
    try:
        values_of = item_value_function(env)
        if values_of is None:
            raise CheckpointError(f"{source}: {config.env_id} does not know each item's "
                                  "expected reward; a retrieval picture needs RecSim")
        reps = np.asarray(run.representations, dtype=np.float32)
        live = np.asarray(env.unwrapped.action_representations, dtype=np.float32)
        if live.shape != reps.shape or not np.array_equal(live, reps):
            raise CheckpointError(f"{source}: the env rebuilt from the run's config retrieves "
                                  "over other items than the run's representations.npy (its "
                                  "catalog changed)")
        obs, _ = env.reset(seed=seed)
        obs = np.array(obs[:1])  # (1, ...) writable: torch wants writable memory
        decision = run.agent.act(obs, explore=False)
        state = obs.reshape(1, -1)
        values = np.asarray(values_of(state), dtype=np.float64)[0]  # (N,)
    finally:
        env.close()
    if decision.candidate_ids is None:
        raise CheckpointError(f"{source}: the agent retrieves no discrete candidates")
    top = min(top, len(values))
    queries = None if decision.queries is None else np.asarray(decision.queries[0], np.float32)
    return RetrievalSnapshot(
        source=Path(source), agent=config.agent, env_id=config.env_id,
        global_step=run.global_step, state=state[0].astype(np.float32), representations=reps,
        values=values, queries=queries,
        candidates=np.asarray(decision.candidate_ids[0], dtype=np.int64),
        scores=np.asarray(decision.candidate_scores[0], dtype=np.float64),
        slate=np.asarray(decision.actions, dtype=np.int64).reshape(-1),
        best=np.argsort(-values, kind="stable")[:top].astype(np.int64),
        neighbours_per_query=int(getattr(run.agent, "neighbours_per_query", 1) or 1))


@dataclass(frozen=True)
class Projection:
    """The first two principal components of a set of representations."""

    mean: np.ndarray  # (D,)
    components: np.ndarray  # (2, D), rows of unit length (zero rows when D < 2)
    explained: np.ndarray  # (2,) share of the variance along each

    @classmethod
    def fit(cls, x: np.ndarray) -> Projection:
        x = np.asarray(x, dtype=np.float64)
        mean = x.mean(axis=0)
        _, sing, vt = np.linalg.svd(x - mean, full_matrices=False)
        # the sign of a singular vector is arbitrary: make each one's largest loading positive
        signs = np.sign(vt[np.arange(len(vt)), np.abs(vt).argmax(axis=1)])
        vt = vt * np.where(signs == 0, 1.0, signs)[:, None]
        variance = sing ** 2
        share = variance / variance.sum() if variance.sum() > 0 else np.zeros_like(variance)
        components = np.zeros((2, x.shape[1]))
        explained = np.zeros(2)
        used = min(2, len(vt))
        components[:used], explained[:used] = vt[:used], share[:used]
        return cls(mean, components, explained)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """``(..., D)`` -> ``(..., 2)``."""
        return (np.asarray(x, dtype=np.float64) - self.mean) @ self.components.T


def draw(snapshots: list[RetrievalSnapshot], out: str | Path, *,
         labels: list[str] | None = None, columns: int | None = None,
         title: str | None = None) -> Path:
    """One panel per snapshot; the PNG is written atomically to ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not snapshots:
        raise UsageError("a picture needs at least one run")
    labels = labels or [s.name for s in snapshots]
    n = len(snapshots)
    columns = columns or (2 if n == 4 else min(n, 3))
    rows = -(-n // columns)
    fig, axes = plt.subplots(rows, columns, figsize=(5.6 * columns, 5.4 * rows),
                             squeeze=False)
    # one catalog in every panel: one projection and the same axes, so panels compare
    same = all(s.representations.shape == snapshots[0].representations.shape
               and np.array_equal(s.representations, snapshots[0].representations)
               for s in snapshots)
    shared = Projection.fit(snapshots[0].representations) if same else None
    limits = None
    if same:
        points = [shared(snapshots[0].representations)] + [
            shared(s.queries) for s in snapshots if s.queries is not None]
        limits = _limits(np.concatenate(points))
    for ax, snap, label in zip(axes.flat, snapshots, labels, strict=False):
        _panel(ax, snap, label, shared or Projection.fit(snap.representations), limits)
    for ax in list(axes.flat)[n:]:
        ax.set_visible(False)
    handles, names = axes.flat[0].get_legend_handles_labels()
    fig.legend(handles, names, loc="lower center", ncol=len(names), frameon=False,
               fontsize=9)
    if title:
        fig.suptitle(title)
    fig.tight_layout(rect=(0, 0.05, 1, 0.97 if title else 1))
    out = Path(out)
    with atomic_path(out) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
    return out


def _limits(points: np.ndarray) -> tuple[tuple[float, float], tuple[float, float]]:
    low, high = points.min(axis=0), points.max(axis=0)
    pad = 0.05 * np.maximum(high - low, 1e-6)
    return (low[0] - pad[0], high[0] + pad[0]), (low[1] - pad[1], high[1] + pad[1])


def _panel(ax: Any, snap: RetrievalSnapshot, label: str, project: Projection,
           limits: Any) -> None:
    items = project(snap.representations)  # (N, 2)
    order = np.argsort(snap.values, kind="stable")  # the best items drawn last, on top
    dots = ax.scatter(items[order, 0], items[order, 1], c=snap.values[order], s=7,
                      cmap="viridis", alpha=0.7, linewidths=0, zorder=1)
    ax.figure.colorbar(dots, ax=ax, fraction=0.046, pad=0.02,
                       label="expected reward of the item (this state)")
    best = items[snap.best]
    ax.scatter(best[:, 0], best[:, 1], marker="*", s=190, c="gold", edgecolors="black",
               linewidths=0.8, zorder=3, label=f"top {len(snap.best)} items (exact)")
    cand = items[snap.candidates]
    if snap.queries is not None:
        q = project(snap.queries)  # (q, 2)
        per = max(1, len(snap.candidates) // max(len(q), 1))
        for j, point in enumerate(cand):  # candidate j came from query j // per
            src = q[min(j // per, len(q) - 1)]
            ax.plot([src[0], point[0]], [src[1], point[1]], color="crimson", lw=0.9,
                    ls="--", alpha=0.8, zorder=2)
        ax.scatter(q[:, 0], q[:, 1], marker="X", s=110, c="crimson", edgecolors="white",
                   linewidths=0.8, zorder=5, label="queries")
    ax.scatter(cand[:, 0], cand[:, 1], marker="o", s=260, facecolors="none",
               edgecolors="crimson", linewidths=1.8, zorder=4, label="retrieved items")
    picked = items[snap.slate]
    ax.scatter(picked[:, 0], picked[:, 1], marker="s", s=520, facecolors="none",
               edgecolors="black", linewidths=2.2, zorder=6, label="selection Q's pick")
    facts = snap.facts()
    ax.set_title(f"{label}\npick: {facts['picked_ratio']:.0%} of the best item's value, "
                 f"rank {facts['picked_rank']}/{len(snap.values)}; "
                 f"{facts['candidates_in_top']}/{len(snap.candidates)} retrieved in top "
                 f"{len(snap.best)}", fontsize=10)
    ax.set_xlabel(f"PC 1 of the item representations ({project.explained[0]:.0%})")
    ax.set_ylabel(f"PC 2 ({project.explained[1]:.0%})")
    if limits is not None:
        ax.set_xlim(*limits[0])
        ax.set_ylim(*limits[1])
    ax.grid(alpha=0.2)
