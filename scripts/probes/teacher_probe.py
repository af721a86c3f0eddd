"""Teacher probe: how well does a selection Q rank a RecSim-10k catalog from random data?

Collects N uniformly random transitions of the RecSim preset (10 000 items, D = 30), fits
``SelectionLearner`` on them by TD (``gamma`` > 0: target ``r + gamma max_catalog
Q_targ(s', .)``) and prints, after 500 ... 20 000 updates, the true value of its catalog
arg-max relative to the best item ("ratio") and its within-state correlation with the
true item values, on 256 fresh users.

    python scripts/probes/teacher_probe.py --form two-tower --gamma 0 --transitions 100000
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

import flair_rec.envs
from flair_rec.agents import AgentConfig, EnvSpec
from flair_rec.agents.selection import SelectionLearner


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--transitions", type=int, default=100_000)
    parser.add_argument("--form", default="two-tower", choices=("mlp", "two-tower"))
    parser.add_argument("--gamma", type=float, default=0.0)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--updates", type=int, default=20_000)
    args = parser.parse_args()
    torch.set_num_threads(1)
    env = flair_rec.envs.make_vector("FlairRec/RecSim-v0", 16, seed=0)
    spec = EnvSpec.from_env(env)
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=0)
    states, actions, rewards, next_states = [], [], [], []
    for _ in range(args.transitions // 16):
        action = rng.integers(0, spec.num_items, 16)
        next_obs, reward, *_ = env.step(action)
        states.append(obs), actions.append(action), rewards.append(reward)
        next_states.append(next_obs)
        obs = next_obs  # the 20-step truncation resets are rare enough to ignore here
    s_all, s2_all = torch.tensor(np.concatenate(states)), torch.tensor(np.concatenate(next_states))
    a_all = torch.tensor(np.concatenate(actions))
    r_all = torch.tensor(np.concatenate(rewards), dtype=torch.float32)
    learner = SelectionLearner(spec, AgentConfig(selection_form=args.form, gamma=args.gamma,
                                                 lr=args.lr))
    reps = torch.from_numpy(spec.representations)
    users = np.random.default_rng(5).uniform(-1, 1, (256, spec.state_dim)).astype(np.float32)
    values = env.model.item_values(users)  # (256, N) exact expected rewards
    start = time.perf_counter()
    for update in range(1, args.updates + 1):
        idx = torch.from_numpy(rng.integers(0, len(s_all), 256))
        target = r_all[idx]
        if args.gamma > 0:
            with torch.no_grad():
                target = target + args.gamma * learner.q_target.score_catalog(
                    s2_all[idx], reps).max(dim=1).values
        learner.update(s_all[idx], reps[a_all[idx]][:, None, :], target)
        if update in (500, 1_000, 2_000, 5_000, 10_000, 20_000):
            with torch.no_grad():
                scores = learner.q.score_catalog(torch.from_numpy(users), reps).numpy()
            ratio = (values[np.arange(256), scores.argmax(1)] / values.max(1)).mean()
            corr = np.mean([np.corrcoef(scores[i], values[i])[0, 1] for i in range(32)])
            print(f"{update:>6} updates: ratio {ratio:.3f} corr {corr:.3f} "
                  f"({time.perf_counter() - start:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
