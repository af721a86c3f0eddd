"""Measured speeds of whole ``flair-rec train`` runs, for time estimates only.

Env steps per second of a run (evaluations and checkpoints included) with one torch thread
on the project's 2-core reference machine, by (env preset, agent). ``flair-rec train``
prints the estimate of its run at start; ``flair-rec experiment run`` sums them over a
grid (preferring the speeds of runs already finished in the experiment folder). Rough:
other configurations and machines differ, and a pair without a measurement has no estimate.

Sources:

* RecSim flair: `make demo`'s 48 000-step run of the preset (evaluations included, load
  ~0.5, 2026-12-21, after the training-speed work);
* RecSim ddpg-knn and dqn-oracle: benchmarks/RESULTS.md, "The full Table 1 budget, run"
  and the `flair-rec bench train` table beside it (idle machine);
* joint, ddpg2-knn, flair-no-cascade and the recsim-5k preset: the median run of
  docs/results/fig5-action-set.toml and fig6-ablations.toml (40 000 steps, two workers,
  2026-12-20);
* the other RecSim agents: the run times of docs/results/fig4-recsim.toml (40 000 steps, one
  worker next to one other job, 2026-12-20);
* MineWorld-small: the median run of docs/results/fig4-mineworld.toml (24 000 steps, one
  worker, 2026-12-20);
* Reacher, CEM: the median run of docs/results/fig4-reacher-cem.toml (30 000 steps, two
  workers, 2026-12-20). The other Reacher agents' runs predate ``summary.json``'s speeds
  being kept: no estimate.
* recsim-100k and recsim-1m: seed 0 of docs/results/recsim-100k.toml (640 000 steps, two
  workers next to other jobs, load 4-13) and of docs/results/recsim-1m.toml (one worker,
  load 4-6), 2026-12-21: slower than an idle machine gives.
"""

from __future__ import annotations

REFERENCE_STEPS_PER_SECOND: dict[tuple[str, str], float] = {
    ("recsim", "flair"): 552.0, ("recsim", "ddpg-knn"): 1732.0,
    ("recsim", "dqn-oracle"): 3100.0,
    ("recsim", "cem"): 300.0, ("recsim", "flair-diversity"): 270.0,
    ("recsim", "flair-no-cascade"): 514.0, ("recsim", "ddpg2-knn"): 2268.0,
    ("recsim", "savo"): 300.0, ("recsim", "sac-knn"): 670.0, ("recsim", "joint"): 744.0,
    ("recsim-5k", "flair"): 484.0, ("recsim-5k", "ddpg-knn"): 2021.0,
    ("recsim-5k", "ddpg2-knn"): 1651.0, ("recsim-5k", "joint"): 679.0,
    ("mine-world-small", "flair"): 360.0, ("mine-world-small", "dqn-oracle"): 855.0,
    ("mine-world-small", "ddpg-knn"): 668.0, ("mine-world-small", "ddpg2-knn"): 491.0,
    ("mine-world-small", "savo"): 363.0, ("mine-world-small", "sac-knn"): 402.0,
    ("mine-world-small", "joint"): 560.0, ("mine-world-small", "flair-no-cascade"): 455.0,
    ("mine-world-small", "flair-diversity"): 353.0, ("mine-world-small", "cem"): 228.0,
    ("reacher-d5", "cem"): 71.0, ("reacher", "cem"): 44.0,
    ("recsim-100k", "flair"): 68.0, ("recsim-100k", "ddpg-knn"): 126.0,
    ("recsim-1m", "flair"): 136.0, ("recsim-1m", "ddpg-knn"): 528.0,
}


def reference_speed(env: str, agent: str) -> float | None:
    """Env steps/s measured for ``agent`` on the ``env`` preset, or ``None``."""
    return REFERENCE_STEPS_PER_SECOND.get((env, agent))
