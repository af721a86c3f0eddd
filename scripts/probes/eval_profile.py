"""Where one evaluation's CPU time goes: cProfile of ``Trainer.evaluate`` on a preset.

Builds the preset's trainer (FLAIR), runs the 4 096-step random warm-up and one learning
vector step, then profiles one evaluation with its references on (32 greedy episodes, the
retrieval diagnostics, the best item on the same users, the index's recall@1).

    python scripts/probes/eval_profile.py [PRESET] [--rows 35]
"""

from __future__ import annotations

import argparse
import cProfile
import dataclasses
import pstats
import tempfile
import time
from pathlib import Path

from flair_rec.threads import configure_threads


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("preset", nargs="?", default="recsim-1m")
    parser.add_argument("--agent", default="flair")
    parser.add_argument("--rows", type=int, default=35)
    args = parser.parse_args()
    configure_threads(1, 1)
    from flair_rec.config import resolve_config
    from flair_rec.training import Trainer

    warmup = 4096
    config = resolve_config(args.preset, agent=args.agent, steps=warmup + 32,
                            sets=[f"warmup_steps={warmup}", "eval_every=0",
                                  "checkpoint_every=0", "reference_episodes=0", "threads=1"])
    with tempfile.TemporaryDirectory() as tmp:
        trainer = Trainer(config, Path(tmp) / "run")
        trainer.run(stop_after_vector_steps=warmup // config.num_envs + 1)
        trainer.config = dataclasses.replace(trainer.config, reference_episodes=32)
        profiler = cProfile.Profile()
        cpu = time.process_time()
        profiler.enable()
        trainer.evaluate()
        profiler.disable()
        print(f"one evaluation: {time.process_time() - cpu:.1f} CPU s")
        pstats.Stats(profiler).sort_stats("cumulative").print_stats(args.rows)
        trainer.close()


if __name__ == "__main__":
    main()
