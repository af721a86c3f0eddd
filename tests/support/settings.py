"""Settings of the tiny training runs the tests make (a few seconds each)."""

from __future__ import annotations

# A tiny RecSim: 200 items, D = 8, 4 envs; every run below takes a few seconds.
TINY = [
    "env.num_items=200", "env.dim=8", "num_envs=4", "warmup_steps=64", "eval_every=160",
    "eval_episodes=4", "eval_envs=4", "reference_episodes=4", "checkpoint_every=160",
    "buffer_size=5000", "agent.batch_size=32", "agent.actor_hidden=[32, 32]",
    "agent.critic_hidden=[32]", "agent.encoder_dim=16", "rows_per_part=200",
]

# The tiny RecSim run of the export tests: no evaluations, checkpoints or decision log, so a
# few hundred steps are all the time it takes (the weights leave their init).
EXPORT_TINY = [
    "env.num_items=200", "env.dim=8", "num_envs=4", "warmup_steps=64", "eval_every=0",
    "eval_episodes=4", "eval_envs=4", "reference_episodes=4", "checkpoint_every=0",
    "buffer_size=2000", "agent.batch_size=32", "agent.actor_hidden=[32, 32]",
    "agent.critic_hidden=[32]", "agent.encoder_dim=16", "agent.selection_hidden=[32]",
    "log_decisions=false",
]

# The RecSim world of the collected logs the OBP export and the operations tests share
# (identity features: the user responds to the representations).
SIM = {"num_items": 150, "dim": 6, "complexity": "identity", "score_scale": 3.0,
       "no_click_mass": 1.0}
