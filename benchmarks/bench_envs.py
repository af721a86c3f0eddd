"""Environment benchmark: speed of every env and the returns of reference policies.

Run through the CLI (the numbers in ``benchmarks/RESULTS.md`` come from it)::

    flair-rec bench envs [--quick] [--out-json envs.json]

or ``python benchmarks/bench_envs.py [--quick]``.

* RecSim (``FlairRec/RecSim-v0``, 10 000 items, D = 30): user-steps/s of the
  native vector env with 16 users (target >= 50 000) and of one gymnasium-made
  env; the per-episode return (20 steps) of the random policy, of the naive
  "nearest representation" heuristic and of the best-item reference (exact
  scan of the catalog), also on the 5 000-item and D = 60 presets and, for
  contrast, with ``complexity="identity"``.
* MineWorld: steps/s (random actions; made env and ``unwrapped``) and the return
  of the random policy and of the planner (``flair_rec.envs.mineworld_planner``).
* Complex Reacher: steps/s next to raw gymnasium ``Reacher-v5`` (random actions;
  target: ours within 20% of raw), both ``gymnasium.make``-wrapped (order /
  checker / time-limit wrappers) and ``unwrapped``, and the random return.

Timings are the best of ``repeats`` interleaved runs (least disturbed by other
load on a shared machine); numpy runs on one thread.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import importlib.util  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from typing import Any  # noqa: E402

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

import flair_rec.envs  # noqa: E402,F401 - registers the ids
from flair_rec.envs import is_available, make_vector  # noqa: E402
from flair_rec.utils import atomic_write_json  # noqa: E402

RECSIM_USERS = 16


def _best_of(repeats: int, fn: Callable[[], float]) -> float:
    return max(fn() for _ in range(repeats))


def _single_env_sps(env: gym.Env, actions: np.ndarray) -> float:
    """Steps/s of ``env`` over ``actions`` (one per step), resetting on episode end."""
    env.reset(seed=0)
    start = time.perf_counter()
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    return len(actions) / (time.perf_counter() - start)


def recsim_speed(vector_steps: int, repeats: int) -> dict[str, float]:
    """User-steps/s of the vector env (16 users, 10k items) and steps/s of one env."""
    envs = make_vector("FlairRec/RecSim-v0", RECSIM_USERS, seed=0)
    actions = np.random.default_rng(0).integers(
        0, envs.single_action_space.n, size=(vector_steps, RECSIM_USERS))

    def vector_run() -> float:
        envs.reset(seed=0)
        start = time.perf_counter()
        for action in actions:
            envs.step(action)
        return vector_steps * RECSIM_USERS / (time.perf_counter() - start)

    single = gym.make("FlairRec/RecSim-v0")
    single_actions = actions.ravel()[: vector_steps * 4]
    return {
        "vector_user_steps_per_s": _best_of(repeats, vector_run),
        "single_env_steps_per_s": _best_of(repeats, lambda: _single_env_sps(single,
                                                                            single_actions)),
    }


def recsim_returns(env_id: str, episodes: int, users: int = 64,
                   **kwargs: Any) -> dict[str, float]:
    """Mean (and standard error of the) episode return of random / nearest / best policies."""
    envs = make_vector(env_id, users, **kwargs)
    rounds = max(1, episodes // users)
    result: dict[str, float] = {}
    for policy in ("random", "nearest", "best"):
        rng = np.random.default_rng(0)
        obs, _ = envs.reset(seed=1234)  # same users for every policy
        returns = np.zeros(users)
        finished: list[float] = []
        while len(finished) < rounds * users:
            if policy == "random":
                slates = rng.integers(0, envs.model.num_items, size=(users, 1))
            elif policy == "nearest":
                slates = envs.nearest_item_heuristic(obs)
            else:
                slates = envs.best_item_reference(obs)
            obs, rewards, terminated, truncated, info = envs.step(envs.to_actions(slates))
            returns += rewards
            for i in np.flatnonzero(terminated | truncated):
                finished.append(returns[i])
                returns[i] = 0.0
        values = np.asarray(finished[: rounds * users])
        result[policy] = float(values.mean())
        result[f"{policy}_stderr"] = float(values.std(ddof=1) / np.sqrt(len(values)))
    result["random_over_best"] = result["random"] / result["best"]
    result["nearest_over_best"] = result["nearest"] / result["best"]
    result["episodes"] = float(rounds * users)
    return result


def _random_return(env: gym.Env, episodes: int, seed: int = 0) -> float:
    env.action_space.seed(seed)
    total = 0.0
    for episode in range(episodes):
        env.reset(seed=seed + episode)
        done = False
        while not done:
            _, reward, terminated, truncated, _ = env.step(env.action_space.sample())
            total += float(reward)
            done = terminated or truncated
    return total / episodes


def mineworld(steps: int, episodes: int, repeats: int) -> dict[str, float] | None:
    """Steps/s (made and unwrapped), random and planner returns; None without the module."""
    if not is_available("FlairRec/MineWorld-v0"):
        return None
    env = gym.make("FlairRec/MineWorld-v0")
    actions = np.random.default_rng(0).integers(0, env.action_space.n, size=steps)
    made_runs, unwrapped_runs = [], []
    for _ in range(repeats):  # interleaved, so load affects both alike
        made_runs.append(_single_env_sps(env, actions))
        unwrapped_runs.append(_single_env_sps(env.unwrapped, actions))
    result = {
        "steps_per_s": max(made_runs),
        "unwrapped_steps_per_s": max(unwrapped_runs),
        "random_return": _random_return(env, episodes),
    }
    if importlib.util.find_spec("flair_rec.envs.mineworld_planner") is not None:
        from flair_rec.envs.mineworld_planner import optimal_return

        planned = []
        for episode in range(episodes):
            env.reset(seed=episode)
            planned.append(optimal_return(env))
        result["planner_return"] = float(np.mean(planned))
    return result


def reacher(steps: int, episodes: int, repeats: int) -> dict[str, float] | None:
    """Steps/s of ours and raw Reacher-v5 (made and unwrapped), ratios, random return."""
    if not is_available("FlairRec/Reacher-v0"):
        return None
    ours = gym.make("FlairRec/Reacher-v0")
    raw = gym.make("Reacher-v5", max_episode_steps=250)
    rng = np.random.default_rng(0)
    ours_actions = rng.uniform(-1, 1, (steps, *ours.action_space.shape)).astype(np.float32)
    raw_actions = rng.uniform(-1, 1, (steps, 2)).astype(np.float32)
    cases = {  # result key -> (env, actions)
        "raw_reacher_v5_steps_per_s": (raw, raw_actions),
        "steps_per_s": (ours, ours_actions),
        "raw_reacher_v5_unwrapped_steps_per_s": (raw.unwrapped, raw_actions),
        "unwrapped_steps_per_s": (ours.unwrapped, ours_actions),
    }
    runs: dict[str, list[float]] = {key: [] for key in cases}
    for _ in range(repeats):  # interleaved, so load affects all alike
        for key, (env, actions) in cases.items():
            runs[key].append(_single_env_sps(env, actions))
    result = {key: max(values) for key, values in runs.items()}
    result["random_return"] = _random_return(ours, episodes)
    result["speed_vs_raw"] = result["steps_per_s"] / result["raw_reacher_v5_steps_per_s"]
    result["unwrapped_speed_vs_raw"] = (result["unwrapped_steps_per_s"]
                                        / result["raw_reacher_v5_unwrapped_steps_per_s"])
    return result


def run(*, quick: bool = False, echo: Callable[[str], None] = print) -> dict[str, Any]:
    """All figures as one dict (what ``--out-json`` writes)."""
    repeats = 2 if quick else 3
    vector_steps = 500 if quick else 3000
    episodes = 128 if quick else 1024
    other_episodes = 10 if quick else 50
    other_steps = 2000 if quick else 20_000
    results: dict[str, Any] = {}
    echo("RecSim speed ...")
    results["recsim_speed"] = recsim_speed(vector_steps, repeats)
    for name, env_id, kwargs in (
        ("recsim_10k_d30", "FlairRec/RecSim-v0", {}),
        ("recsim_10k_d30_identity", "FlairRec/RecSim-v0", {"complexity": "identity"}),
        ("recsim_5k_d30", "FlairRec/RecSim-5k-v0", {}),
        ("recsim_10k_d60", "FlairRec/RecSim-d60-v0", {}),
    ):
        echo(f"RecSim returns {name} ...")
        results[name] = recsim_returns(env_id, episodes, **kwargs)
    echo("MineWorld ...")
    results["mineworld"] = mineworld(other_steps, other_episodes, repeats)
    echo("Reacher ...")
    results["reacher"] = reacher(other_steps, other_episodes, repeats)
    return results


def format_table(results: dict[str, Any]) -> str:
    """The Markdown table of ``benchmarks/RESULTS.md`` from :func:`run`'s figures."""
    speed = results["recsim_speed"]
    lines = [
        "| env | speed | random return | reference return | heuristic return |",
        "|---|---|---|---|---|",
        f"| RecSim vector env, 10k items x 16 users | "
        f"{speed['vector_user_steps_per_s']:,.0f} user-steps/s | | | |",
        f"| RecSim single env (gymnasium.make) | {speed['single_env_steps_per_s']:,.0f} "
        f"steps/s | | | |",
    ]
    for name in ("recsim_10k_d30", "recsim_10k_d30_identity", "recsim_5k_d30",
                 "recsim_10k_d60"):
        r = results[name]
        lines.append(
            f"| {name} ({int(r['episodes'])} episodes) | | "
            f"{r['random']:.3f} ± {r['random_stderr']:.3f} ({100 * r['random_over_best']:.1f}%)"
            f" | best item {r['best']:.3f} ± {r['best_stderr']:.3f} | nearest repr. "
            f"{r['nearest']:.3f} ± {r['nearest_stderr']:.3f} "
            f"({100 * r['nearest_over_best']:.1f}%) |")
    for name, key, row in (("MineWorld", "mineworld", _mineworld_row),
                           ("Reacher", "reacher", _reacher_row)):
        figures = results.get(key)
        lines.append(f"| {name} | module not present | | | |" if figures is None
                     else row(figures))
    return "\n".join(lines)


def _mineworld_row(mine: dict[str, Any]) -> str:
    """The table's MineWorld row from :func:`mineworld`'s figures."""
    planner = mine.get("planner_return")
    planner_text = "planner n/a" if planner is None else f"planner {planner:.3f}"
    return (f"| MineWorld-v0 | {mine['steps_per_s']:,.0f} steps/s "
            f"({mine['unwrapped_steps_per_s']:,.0f} unwrapped) | "
            f"{mine['random_return']:.3f} | {planner_text} | |")


def _reacher_row(reach: dict[str, Any]) -> str:
    """The table's Reacher row from :func:`reacher`'s figures."""
    return (f"| Reacher-v0 (D = 50) | {reach['steps_per_s']:,.0f} steps/s vs raw "
            f"Reacher-v5 {reach['raw_reacher_v5_steps_per_s']:,.0f} "
            f"({100 * reach['speed_vs_raw']:.0f}%); unwrapped "
            f"{reach['unwrapped_steps_per_s']:,.0f} vs "
            f"{reach['raw_reacher_v5_unwrapped_steps_per_s']:,.0f} "
            f"({100 * reach['unwrapped_speed_vs_raw']:.0f}%) | "
            f"{reach['random_return']:.3f} | | |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="Fewer steps and episodes.")
    parser.add_argument("--out-json", default=None, help="Also write the figures as JSON.")
    args = parser.parse_args()
    results = run(quick=args.quick)
    print(format_table(results))
    if args.out_json:
        atomic_write_json(args.out_json, results)


if __name__ == "__main__":
    main()
