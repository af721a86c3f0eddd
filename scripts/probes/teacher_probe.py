"""Teacher probe: how well does a selection Q rank a RecSim catalog, and what ranks it better?

Collects ``--transitions`` uniformly random transitions of a RecSim preset (default the
10 000-item Table 1 preset, its non-linear item features), fits a ``SelectionLearner`` on
them and prints, at checkpoints up to ``--updates``, the true value of its catalog arg-max
relative to the best item ("ratio": what a perfect retriever serving this selection Q
would get) and its within-state correlation with the true item values, on 256 fresh users.

What it fits (one change at a time against the preset's selection Q):

* ``--link identity|logistic``: MSE on the reward, or cross-entropy on the click through a
  sigmoid (with m = 1 RecSim's click is a logistic of the user-item score against the
  no-click mass, so the logistic link is the model's own form);
* ``--target reward|expected``: the observed reward (a click, 0 or 1) or the env's exact
  expected reward of the executed item (a ceiling: what no agent sees);
* ``--tower-dim``, ``--selection-hidden``, ``--state-hidden``: the two towers' sizes;
* ``--gamma`` > 0: a TD target ``r + gamma max_catalog Q_targ(s', .)`` instead.

    python scripts/probes/teacher_probe.py --link logistic --transitions 640000 --updates 40000
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

import flair_rec.envs
from flair_rec.agents import AgentConfig, EnvSpec
from flair_rec.agents.selection import SelectionLearner
from flair_rec.config import resolve_config


def _sizes(text: str) -> tuple[int, ...]:
    return tuple(int(v) for v in text.split(",") if v)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="recsim", help="RecSim preset")
    parser.add_argument("--complexity", default=None, help="env.complexity (default: preset)")
    parser.add_argument("--transitions", type=int, default=100_000)
    parser.add_argument("--form", default="two-tower", choices=("mlp", "two-tower"))
    parser.add_argument("--link", default="identity", choices=("identity", "logistic"))
    parser.add_argument("--target", default="reward", choices=("reward", "expected"))
    parser.add_argument("--tower-dim", type=int, default=32)
    parser.add_argument("--selection-hidden", type=_sizes, default=(64, 32))
    parser.add_argument("--state-hidden", type=_sizes, default=())
    parser.add_argument("--gamma", type=float, default=0.0)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--updates", type=int, default=20_000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    env_kwargs = dict(resolve_config(args.env).env_kwargs)
    if args.complexity:
        env_kwargs["complexity"] = args.complexity
    env = flair_rec.envs.make_vector("FlairRec/RecSim-v0", 16, seed=args.seed, **env_kwargs)
    spec = EnvSpec.from_env(env)
    rng = np.random.default_rng(args.seed)
    obs, _ = env.reset(seed=args.seed)
    states, actions, rewards, expected, next_states = [], [], [], [], []
    for _ in range(args.transitions // 16):
        action = rng.integers(0, spec.num_items, 16)
        expected.append(env.expected_reward(obs, action[:, None]))
        next_obs, reward, *_ = env.step(action)
        states.append(obs), actions.append(action), rewards.append(reward)
        next_states.append(next_obs)
        obs = next_obs  # the 20-step truncation resets are rare enough to ignore here
    s_all, s2_all = torch.tensor(np.concatenate(states)), torch.tensor(np.concatenate(next_states))
    a_all = torch.tensor(np.concatenate(actions))
    r_all = torch.tensor(np.concatenate(rewards if args.target == "reward" else expected),
                         dtype=torch.float32)
    learner = SelectionLearner(spec, AgentConfig(
        selection_form=args.form, selection_link=args.link, gamma=args.gamma, lr=args.lr,
        tower_dim=args.tower_dim, selection_hidden=args.selection_hidden,
        tower_state_hidden=args.state_hidden))
    reps = torch.from_numpy(spec.representations)
    users = np.random.default_rng(5).uniform(-1, 1, (256, spec.state_dim)).astype(np.float32)
    values = env.model.item_values(users)  # (256, N) exact expected rewards
    print(f"{args}: best item {values.max(1).mean():.4f} per step, random "
          f"{values.mean():.4f}", flush=True)
    checkpoints = {u for u in (500, 1_000, 2_000, 5_000, 10_000, 20_000, 40_000, 80_000,
                               160_000) if u <= args.updates} | {args.updates}
    start = time.perf_counter()
    for update in range(1, args.updates + 1):
        idx = torch.from_numpy(rng.integers(0, len(s_all), args.batch))
        target = r_all[idx]
        if args.gamma > 0:
            with torch.no_grad():
                target = target + args.gamma * learner.q_target.score_catalog(
                    s2_all[idx], reps).max(dim=1).values
        learner.update(s_all[idx], reps[a_all[idx]][:, None, :], target)
        if update in checkpoints:
            with torch.no_grad():
                scores = learner.q.score_catalog(torch.from_numpy(users), reps).numpy()
            ratio = (values[np.arange(256), scores.argmax(1)] / values.max(1)).mean()
            corr = np.mean([np.corrcoef(scores[i], values[i])[0, 1] for i in range(32)])
            print(f"{update:>6} updates: ratio {ratio:.3f} corr {corr:.3f} "
                  f"({time.perf_counter() - start:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
