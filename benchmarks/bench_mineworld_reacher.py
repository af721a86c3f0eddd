"""Single-env speed of MineWorld and of the complex Reacher vs raw Reacher-v5.

    .venv/bin/python benchmarks/bench_mineworld_reacher.py [--steps N] [--repeats R]

Random actions, resets on episode end; each env is timed ``repeats`` times,
interleaved (so machine load affects all alike); the best run is printed
(the least disturbed by other load on a shared machine).
Both "made" (``gymnasium.make``: order/checker/time-limit wrappers) and
``unwrapped`` figures are given; the Reacher overhead is ours / raw.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
from gymnasium.envs.registration import EnvSpec  # noqa: E402


def steps_per_second(env: gym.Env, actions: np.ndarray) -> float:
    env.reset(seed=0)
    start = time.perf_counter()
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    return len(actions) / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    rng = np.random.default_rng(0)

    def spec(entry_point: str, steps: int, **kwargs) -> EnvSpec:
        return EnvSpec(
            id="Bench-v0", entry_point=entry_point, kwargs=kwargs, max_episode_steps=steps
        )

    mine = gym.make(spec("flair_rec.envs.mineworld:MineWorldEnv", 100))
    ours = gym.make(spec("flair_rec.envs.reacher:ComplexReacherEnv", 250))
    raw = gym.make("Reacher-v5", max_episode_steps=250)
    mine_actions = rng.integers(0, mine.action_space.n, args.steps)
    ours_actions = rng.uniform(-1, 1, (args.steps, 50)).astype(np.float32)
    raw_actions = rng.uniform(-1, 1, (args.steps, 2)).astype(np.float32)
    cases = {
        "mineworld made": (mine, mine_actions),
        "mineworld unwrapped": (mine.unwrapped, mine_actions),
        "reacher-v5 raw made": (raw, raw_actions),
        "complex reacher made": (ours, ours_actions),
        "reacher-v5 raw unwrapped": (raw.unwrapped, raw_actions),
        "complex reacher unwrapped": (ours.unwrapped, ours_actions),
    }
    results: dict[str, list[float]] = {name: [] for name in cases}
    for _ in range(args.repeats):
        for name, (env, actions) in cases.items():
            results[name].append(steps_per_second(env, actions))
    medians = {name: max(values) for name, values in results.items()}
    for name, value in medians.items():
        print(f"{name:28s} {value:10.0f} steps/s")
    for kind in ("made", "unwrapped"):
        ratio = medians[f"complex reacher {kind}"] / medians[f"reacher-v5 raw {kind}"]
        print(f"complex / raw Reacher ({kind}): {ratio:.2f}")


if __name__ == "__main__":
    main()
