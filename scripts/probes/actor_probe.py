"""Actor probe: can FLAIR's actors learn state-dependent queries from a good, frozen teacher?

Loads the selection Q of a trained two-tower run (e.g. a ``dqn-oracle`` run of the RecSim
preset), freezes it, and trains only FLAIR's actors and critics on random users (query
noise 0.2, no env steps). Prints, after 100 ... 3 000 updates, on 256 fresh users: the best
candidate's true value relative to the best item, the greedy pick's, the query spread
across states (units of the query range) and the distinct candidates.

    python scripts/probes/actor_probe.py RUN_DIR [--direct] [--set field=value ...]

``--direct``: the actors climb the frozen selection Q at their queries (no critics).
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import time

import numpy as np
import torch

import flair_rec.envs
from flair_rec.agents import AgentConfig, EnvSpec, make_agent
from flair_rec.agents.gradients import clip_and_step, frozen
from flair_rec.replay import Batch
from flair_rec.training import load_run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("teacher_run")
    parser.add_argument("--direct", action="store_true")
    parser.add_argument("--set", action="append", default=[], dest="sets")
    parser.add_argument("--updates", type=int, default=3_000)
    args = parser.parse_args()
    torch.set_num_threads(1)
    env = flair_rec.envs.make_vector("FlairRec/RecSim-v0", 16, seed=0)
    spec = EnvSpec.from_env(env)
    config = AgentConfig(selection_form="two-tower", critic_form="two-tower",
                         critic_target="selection", gamma=0.0)
    for item in args.sets:
        key, value = item.split("=", 1)
        try:
            value = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            pass
        config = dataclasses.replace(config, **{key: value})
    agent = make_agent("flair", spec=spec, config=config, seed=0)
    teacher = load_run(args.teacher_run).agent
    learner = getattr(teacher, "core", teacher).selection
    agent.core.selection.load_state_dict(learner.state_dict())
    agent.core.selection.update = lambda *a, **k: {}  # frozen teacher
    rng = np.random.default_rng(0)
    users = np.random.default_rng(5).uniform(-1, 1, (256, spec.state_dim)).astype(np.float32)
    values = env.model.item_values(users)
    best = values.max(1)
    low, high = spec.query_bounds()
    start = time.perf_counter()
    for update in range(1, args.updates + 1):
        states = rng.uniform(-1, 1, (256, spec.state_dim)).astype(np.float32)
        decision = agent.act(states, explore=True, step=0)  # query noise at its start value
        if args.direct:
            state = torch.from_numpy(states)
            proposed, _ = agent.actor.cascade_detached_prefixes(state)
            with frozen(agent.core.selection.q):
                loss = -agent.core.selection.q(state, proposed).mean(0).sum()
            clip_and_step(agent.actor_optimizer, loss, agent.actor.actor_parameters(), 10.0)
        else:
            agent.update(Batch(obs=torch.from_numpy(states),
                               actions=torch.from_numpy(decision.actions),
                               rewards=torch.zeros(256), next_obs=torch.from_numpy(states),
                               terminated=torch.ones(256),
                               queries=torch.from_numpy(decision.queries)))
        if update in (100, 300, 1_000, 2_000, 3_000):
            greedy = agent.act(users, explore=False)
            rows = np.arange(256)
            candidate = values[rows[:, None], greedy.candidate_ids].max(1) / best
            picked = values[rows, greedy.actions[:, 0]] / best
            spread = (greedy.queries.std(0) / (high - low)).mean()
            print(f"{update:>5} updates: best candidate {candidate.mean():.3f} picked "
                  f"{picked.mean():.3f} spread {spread:.3f} distinct "
                  f"{len(np.unique(greedy.candidate_ids))} ({time.perf_counter() - start:.0f} s)",
                  flush=True)


if __name__ == "__main__":
    main()
