"""DQN oracle update time at 10 000 items: the MLP and the two-tower selection Q.

One oracle update = the selection Q's regression step on a batch of 256 plus, for gamma
> 0, the next-state max over the whole catalog (``score_catalog`` of the target network).
The MLP form splits its first layer into a state part and a per-item part computed once
per update and scores the catalog in cache-sized chunks; the two-tower form scores it with
one matrix product. Interleaved rounds (MLP, two-tower, MLP, ...), median ms per update.

    python benchmarks/bench_oracle_update.py [--items 10000] [--updates 20] [--threads 1]
"""

from __future__ import annotations

import os
import statistics
import time

import numpy as np
import torch
from script_options import options_parser

from flair_rec.agents import AgentConfig, EnvSpec, make_agent
from flair_rec.replay import Batch


def _batch(spec: EnvSpec, rng: np.random.Generator, rows: int = 256) -> Batch:
    state = torch.from_numpy(rng.uniform(-1, 1, (rows, spec.state_dim)).astype(np.float32))
    actions = torch.from_numpy(rng.integers(0, spec.num_items, (rows, 1)))
    return Batch(obs=state, actions=actions, rewards=torch.from_numpy(
        rng.random(rows).astype(np.float32)), next_obs=state.flip(0),
        terminated=torch.zeros(rows), queries=None)


def main() -> None:
    args = options_parser(__doc__, items=10_000, updates=20, rounds=3, threads=1).parse_args()
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(0)
    reps = rng.uniform(-1, 1, (args.items, 30)).astype(np.float32)
    spec = EnvSpec(obs_shape=(30,), discrete=True, representations=reps, action_dim=30)
    cases = {f"{form}, gamma {gamma}": make_agent("dqn-oracle", spec=spec, config=AgentConfig(
        selection_form=form, gamma=gamma), seed=0)
        for form in ("mlp", "two-tower") for gamma in (0.99, 0.0)}
    times: dict[str, list[float]] = {name: [] for name in cases}
    batch = _batch(spec, rng)
    for agent in cases.values():  # warm-up
        agent.update(batch)
    for _ in range(args.rounds):
        for name, agent in cases.items():
            start = time.perf_counter()
            for _ in range(args.updates):
                agent.update(batch)
            times[name].append((time.perf_counter() - start) / args.updates * 1e3)
    print(f"{args.items} items, batch 256, {args.threads} torch thread(s), load average "
          f"{os.getloadavg()[0]:.1f}")
    for name, values in times.items():
        print(f"  {name:<22} {statistics.median(values):8.1f} ms per update")


if __name__ == "__main__":
    main()
