"""Training from logged decisions (``flair_rec.offline``, ``flair-rec train --logs``).

The log -> transitions conversion on a hand-made log, the two offline safeguards (the CQL
penalty's value, the TD3+BC term's pull), ``train --logs`` -> a run folder ``export`` and
``evaluate`` accept, one-line errors for bad logs, and a learning check: a policy learnt
from uniformly random RecSim decisions beats the random policy in the simulator.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from support.cli import run_main  # noqa: E402

from flair_rec.agents import AgentConfig, EnvSpec, make_agent
from flair_rec.agents.selection import conservative_penalty
from flair_rec.catalog import ItemCatalog
from flair_rec.logs import DecisionLogWriter, open_decisions
from flair_rec.offline import read_transitions
from flair_rec.replay import Batch

IDS = np.array([100, 101, 102, 103, 104], dtype=np.int64)


@pytest.fixture
def catalog(tmp_path) -> tuple[Path, ItemCatalog]:
    rng = np.random.default_rng(0)
    items = ItemCatalog.from_arrays(rng.normal(size=(5, 3)), item_ids=IDS)
    path = tmp_path / "items.parquet"
    items.write(path)
    return path, ItemCatalog.read(path)


def _write(log: Path, **columns) -> None:
    with DecisionLogWriter(log) as writer:
        writer.write({"run_id": "r", **columns})


def _hand_log(log: Path) -> None:
    """Episode 0: steps 0-2, truncated at 2; episode 1: steps 0-1, terminated at 1; episode
    2: one decision (a bandit). Rows shuffled; state i is [i, i, i]."""
    #            row: 0  1  2  3  4  5
    episode = np.array([1, 0, 2, 0, 1, 0])
    step = np.array([1, 2, 0, 0, 0, 1], dtype=np.int32)
    _write(log, episode_id=episode, step=step,
           state=np.repeat(np.arange(6, dtype=np.float32)[:, None], 3, axis=1),
           slate_ids=IDS[[4, 3, 2, 1, 0, 2]][:, None],
           reward=np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0]),
           terminated=np.array([True, False, False, False, False, False]),
           truncated=np.array([False, True, False, False, False, False]))


def test_log_to_transitions(tmp_path, catalog):
    _hand_log(tmp_path / "log")
    got = read_transitions(tmp_path / "log", catalog[1])
    # every row but the truncated last step of episode 0 (row 1: no logged next state)
    assert got.stats == {"decisions": 6, "held_out": 0, "transitions": 5, "episodes": 3,
                         "sequential": 3, "terminal": 1, "bandit": 1, "dropped": 1}
    np.testing.assert_array_equal(got.obs[:, 0], [0, 2, 3, 4, 5])  # log order
    np.testing.assert_array_equal(got.rewards, [1, 3, 4, 5, 6])
    np.testing.assert_array_equal(got.actions[:, 0], [4, 2, 1, 0, 2])  # catalog positions
    # row 0 (ep 1 step 1) terminated; row 2 bandit; row 3 (ep 0 step 0) -> row 5 (step 1);
    # row 4 (ep 1 step 0) -> row 0; row 5 (ep 0 step 1) -> row 1 (the truncated step's state)
    np.testing.assert_array_equal(got.terminated, [1, 1, 0, 0, 0])
    np.testing.assert_array_equal(got.next_obs[:, 0], [0, 2, 5, 0, 1])


def test_sessions_and_gaps(tmp_path, catalog):
    """Served rows: a session's decisions chain by timestamp and its last one is terminal
    (flags null); a gap in ``step`` cuts an episode's chain."""
    _write(tmp_path / "log", episode_id=np.array([7, 8, 9, 3, 3]),
           step=np.array([0, 0, 0, 0, 2], dtype=np.int32),
           timestamp=np.array([30.0, 10.0, 20.0, 0.0, 0.0]),
           session_id=["s", "s", "s", None, None],
           state=np.repeat(np.arange(5, dtype=np.float32)[:, None], 3, axis=1),
           slate_ids=IDS[[0, 1, 2, 3, 4]][:, None], reward=np.ones(5),
           terminated=np.array([None, None, None, False, True]),
           truncated=np.array([None, None, None, False, False]))
    got = read_transitions(tmp_path / "log", catalog[1])
    # session order 1 -> 2 -> 0 (terminal); episode 3: step 0 has no step 1: dropped
    np.testing.assert_array_equal(got.obs[:, 0], [0, 1, 2, 4])
    np.testing.assert_array_equal(got.terminated, [1, 0, 0, 1])
    np.testing.assert_array_equal(got.next_obs[:, 0], [0, 2, 0, 4])
    assert got.stats["dropped"] == 1 and got.stats["episodes"] == 2  # the session, episode 3


def test_cql_penalty_value():
    logged = torch.tensor([[1.0], [0.0]])
    others = torch.tensor([[0.0, 2.0], [1.0, 1.0]])
    expected = ((math.log(math.e + 1 + math.e**2) - 1.0)
                + (math.log(1 + 2 * math.e) - 0.0)) / 2
    assert float(conservative_penalty(logged, others)) == pytest.approx(expected, rel=1e-6)
    # its gradient lowers the other items' Q and raises the logged one's
    logged.requires_grad_(True)
    others.requires_grad_(True)
    conservative_penalty(logged, others).backward()
    assert (others.grad > 0).all() and (logged.grad < 0).all()


def _tiny_agent(safeguard: str, **changes) -> tuple[object, Batch]:
    torch.manual_seed(0)
    reps = np.random.default_rng(1).uniform(size=(20, 3)).astype(np.float32)
    spec = EnvSpec(obs_shape=(4,), discrete=True, representations=reps, action_dim=3)
    config = AgentConfig(k=2, batch_size=32, gamma=0.0, actor_hidden=(16,),
                         critic_hidden=(16,), selection_hidden=(16,), encoder_dim=8,
                         lr=1e-2, actor_lr=1e-2, critic_lr=1e-2, selection_anchor=0.0,
                         offline_safeguard=safeguard, **changes)
    agent = make_agent("flair", spec=spec, config=config, seed=0)
    obs = torch.from_numpy(np.random.default_rng(2).normal(size=(32, 4)).astype(np.float32))
    actions = torch.full((32, 1), 7, dtype=torch.int64)  # every logged decision: item 7
    batch = Batch(obs=obs, actions=actions, rewards=torch.ones(32), next_obs=obs,
                  terminated=torch.ones(32),
                  queries=torch.from_numpy(np.repeat(reps[[7]][None], 32, 0).repeat(2, 1)))
    return agent, batch


def test_bc_term_pulls_queries_to_the_logged_item():
    """With a small bc_alpha (the behaviour term dominates) the queries converge on the one
    logged item; without it they follow the critics wherever they extrapolate."""
    distances = {}
    for safeguard in ("bc", "none"):
        agent, batch = _tiny_agent(safeguard, bc_alpha=0.05)
        logged = torch.from_numpy(agent.spec.representations[7])
        with torch.no_grad():
            before = float(((agent.actor(batch.obs) - logged) ** 2).sum(-1).mean())
        for _ in range(60):
            metrics = agent.update(batch, offline=True)
        with torch.no_grad():
            distances[safeguard] = float(((agent.actor(batch.obs) - logged) ** 2).sum(-1).mean())
        if safeguard == "bc":
            assert metrics["losses/bc"] >= 0
            assert distances["bc"] < 0.2 * before, (before, distances)
    assert distances["bc"] < 0.5 * distances["none"]


def test_cql_lowers_q_of_unlogged_items():
    """With the penalty the logged item out-scores the rest of the catalog; the TD loss
    alone (reward 1 for the logged item, nothing known of the others) does not."""
    gaps = {}
    for safeguard in ("cql", "none"):
        agent, batch = _tiny_agent(safeguard)
        for _ in range(100):
            agent.update(batch, offline=True)
        with torch.no_grad():
            reps = torch.from_numpy(agent.spec.representations)
            q = agent.core.selection.q(batch.obs, reps[None].expand(32, -1, -1))  # (32, 20)
        gaps[safeguard] = float((q[:, 7] - torch.cat([q[:, :7], q[:, 8:]], 1).mean(1)).mean())
    assert gaps["cql"] > 0.3, gaps
    assert gaps["cql"] > gaps["none"] + 0.3, gaps


def _random_log(log: Path, ids: np.ndarray, *, rows: int = 200, dim: int = 3,
                seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    _write(log, episode_id=np.arange(rows) // 10, step=(np.arange(rows) % 10).astype(np.int32),
           state=rng.normal(size=(rows, dim)).astype(np.float32),
           slate_ids=rng.choice(ids, size=(rows, 1)), slate_pscore=np.full(rows, 1 / len(ids)),
           pscore_item_position=np.full((rows, 1), 1 / len(ids)),
           pscore_cascade=np.full((rows, 1), 1 / len(ids)),
           reward=rng.random(rows), terminated=np.zeros(rows, dtype=bool),
           truncated=(np.arange(rows) % 10) == 9)


TINY = ["--set", "agent.batch_size=16", "--set", "agent.actor_hidden=[16]",
        "--set", "agent.critic_hidden=[16]", "--set", "agent.encoder_dim=8"]


def test_train_from_logs_makes_a_run_folder(tmp_path, catalog):
    path, _ = catalog
    _random_log(tmp_path / "log", IDS)
    code, out, err = run_main("train", "--logs", str(tmp_path / "log"), "--catalog",
                               str(path), "--steps", "30", "--out", str(tmp_path / "run"), *TINY)
    assert code == 0, err
    assert "200 decisions -> 180 transitions" in out and "30 updates" in out
    for name in ("config.toml", "checkpoint.pt", "catalog.json", "representations.npy",
                 "item_ids.npy", "summary.json", "offline.json"):
        assert (tmp_path / "run" / name).is_file(), name
    code, out, err = run_main("export", str(tmp_path / "run"), "--out",
                               str(tmp_path / "bundle"))
    assert code == 0, err
    assert (tmp_path / "bundle" / "manifest.json").is_file()
    code, out, err = run_main("evaluate", "--logs", str(tmp_path / "log"), "--policy",
                               str(tmp_path / "bundle"), "--estimators", "ips,snips")
    assert code == 0, err
    assert "SNIPS" in out


def test_holdout_leaves_whole_episodes_out_and_estimates_on_them(tmp_path, catalog,
                                                                monkeypatch):
    path, _ = catalog
    _random_log(tmp_path / "log", IDS)
    monkeypatch.setenv("FLAIR_REC_PROGRESS_SECONDS", "0")  # every update prints a line
    code, out, err = run_main("train", "--logs", str(tmp_path / "log"), "--catalog",
                               str(path), "--steps", "20", "--holdout", "0.3", "--seed", "4",
                               "--out", str(tmp_path / "run"), *TINY)
    assert code == 0, err
    assert "train flair from logs: 20/20 updates (100%)" in err and "critic loss" in err
    held = open_decisions(tmp_path / "run" / "holdout").to_table()
    episodes = set(held.column("episode_id").to_pylist())
    assert held.num_rows == 10 * len(episodes) > 0  # whole episodes of 10 decisions
    assert f"holding out {held.num_rows} of 200 decisions" in out
    # the transitions were made from the other episodes only
    offline = json.loads((tmp_path / "run" / "offline.json").read_text())
    assert offline["held_out"] == held.num_rows
    assert offline["transitions"] == (200 - held.num_rows) // 10 * 9
    line = next(x for x in out.splitlines() if x.startswith("held-out OPE"))
    assert f"held-out OPE on {held.num_rows} decisions" in line
    assert "IPS " in line and "SNIPS " in line and "DR " in line and "logging policy" in line
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    logged = np.mean(held.column("reward").to_numpy())
    assert summary["holdout"]["logged"]["value"] == pytest.approx(logged)
    assert f"logging policy {logged:.4f}" in line
    # the printed numbers are flair-rec evaluate's on the held-out folder
    code, out, err = run_main("evaluate", "--logs", str(tmp_path / "run" / "holdout"),
                               "--policy", str(tmp_path / "run"), "--estimators", "ips",
                               "--out", str(tmp_path / "report.json"))
    assert code == 0, err
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["estimates"]["ips"]["value"] == pytest.approx(summary["holdout"]["ips"]["value"])


def _one_line_error(log: Path, catalog: Path, tmp_path: Path) -> str:
    code, out, err = run_main("train", "--logs", str(log), "--catalog", str(catalog),
                               "--steps", "5", "--out", str(tmp_path / "run"), *TINY)
    assert code != 0
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:"), err
    assert "Traceback" not in err
    assert not (tmp_path / "run").exists()  # refused before the run folder is touched
    return lines[0]


def test_bad_logs_are_one_line_errors(tmp_path, catalog):
    path, _ = catalog
    # item ids not in the catalog
    _random_log(tmp_path / "strangers", np.array([100, 101, 999]), seed=3)
    line = _one_line_error(tmp_path / "strangers", path, tmp_path)
    assert "column 'slate_ids'" in line and "item id 999" in line and "items.parquet" in line
    # a part without the reward column
    (tmp_path / "noreward").mkdir()
    _random_log(tmp_path / "full", IDS)
    table = pq.read_table(tmp_path / "full" / "part-00000.parquet").drop_columns(["reward"])
    pq.write_table(table, tmp_path / "noreward" / "part-00000.parquet")
    line = _one_line_error(tmp_path / "noreward", path, tmp_path)
    assert "part-00000.parquet" in line and "'reward' is missing" in line
    # no parts at all, and a part of zero rows
    (tmp_path / "empty").mkdir()
    assert "no part files" in _one_line_error(tmp_path / "empty", path, tmp_path)
    (tmp_path / "zero").mkdir()
    pq.write_table(table.slice(0, 0).append_column("reward", pa.array([], pa.float64())),
                   tmp_path / "zero" / "part-00000.parquet")
    assert "no decisions" in _one_line_error(tmp_path / "zero", path, tmp_path)
    # states of different lengths
    _write(tmp_path / "ragged", episode_id=np.array([0, 0]), step=np.array([0, 1], np.int32),
           state=[np.zeros(3, np.float32), np.zeros(4, np.float32)],
           slate_ids=IDS[[0, 1]][:, None], reward=np.ones(2))
    line = _one_line_error(tmp_path / "ragged", path, tmp_path)
    assert "column 'state' has 4 values at row 1, expected 3" in line
    # a null reward (a served log never joined with its feedback)
    _write(tmp_path / "nullreward", episode_id=np.array([0]), step=np.array([0], np.int32),
           state=np.zeros((1, 3), np.float32), slate_ids=IDS[[0]][:, None],
           reward=np.array([None], dtype=object))
    assert "column 'reward' row 0 is null" in _one_line_error(
        tmp_path / "nullreward", path, tmp_path)


def test_options_are_checked(tmp_path, catalog):
    path, _ = catalog
    _random_log(tmp_path / "log", IDS)
    code, _, err = run_main("train", "--logs", str(tmp_path / "log"), "--out",
                             str(tmp_path / "run"))
    assert code == 2 and "--logs needs --catalog" in err
    code, _, err = run_main("train", "--logs", str(tmp_path / "log"), "--catalog",
                             str(path), "--set", "agent.offline_safeguard=bcq")
    assert code == 2 and "agent.offline_safeguard" in err and "bcq" in err
    code, _, err = run_main("train", "--logs", str(tmp_path / "log"), "--catalog",
                             str(path), "--agent", "ddpg-knn", "--out", str(tmp_path / "run"))
    assert code == 2 and "training from logs supports flair" in err
    code, _, err = run_main("train", "--logs", str(tmp_path / "log"), "--catalog",
                             str(path), "--set", 'agent.td3=["twin"]', "--set",
                             "agent.offline_safeguard=cql", "--out", str(tmp_path / "run"))
    assert code == 2 and "agent.td3 'twin' with agent.offline_safeguard 'cql'" in err
    assert not (tmp_path / "run").exists()


def test_offline_policy_beats_random_in_the_simulator(tmp_path):
    """Decisions of a uniformly random policy in a small RecSim -> ``train --logs``' trainer
    -> the learnt policy's greedy return in the same simulator, against the random one."""
    from flair_rec.catalog import synthesize_catalog
    from flair_rec.config import resolve_config
    from flair_rec.envs import make_vector
    from flair_rec.offline import OfflineTrainer
    from flair_rec.training import Stepper, rollout_returns

    torch.set_num_threads(1)
    path = tmp_path / "items.parquet"
    pq.write_table(synthesize_catalog(200, 8, seed=0), path)
    items = ItemCatalog.read(path)
    env = make_vector("FlairRec/RecSim-v0", 16, seed=0, catalog=items, score_scale=2.0)
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=0)
    stepper = Stepper(env)  # resets finished users at once (no auto-reset step)
    with DecisionLogWriter(tmp_path / "log") as writer:
        for vector_step in range(20 * 20):  # 20 rounds of 16 users x 20 steps
            actions = rng.integers(0, 200, 16)
            next_obs, _, rewards, terminated, truncated, _ = stepper.step(actions[:, None])
            writer.write({"run_id": "random", "episode_id": vector_step // 20 * 16 + np.arange(16),
                          "step": np.full(16, vector_step % 20, np.int32), "state": obs,
                          "slate_ids": items.item_ids[actions][:, None], "reward": rewards,
                          "terminated": terminated, "truncated": truncated})
            obs = next_obs
    assert truncated.all()  # the log ends on episode ends (20-step episodes)
    config = resolve_config("recsim", catalog=str(path), steps=800, seed=0, sets=[
        "env.score_scale=2.0", "agent.batch_size=64", "agent.gamma=0.5", "agent.lr=0.001",
        "agent.actor_lr=0.001", "agent.critic_lr=0.001", "agent.actor_hidden=[64,64]",
        "agent.critic_hidden=[64]", "agent.encoder_dim=32", "agent.tau=0.01",
        "agent.selection_link=identity"])  # gamma 0.5: the squared error, not the preset's link
    started = __import__("time").perf_counter()
    trainer = OfflineTrainer(config, tmp_path / "run", tmp_path / "log")
    trainer.run()
    seconds = __import__("time").perf_counter() - started
    learnt = rollout_returns(env, lambda o: trainer.agent.act(o, explore=False).actions,
                              64, seed=7)
    random_return = rollout_returns(env, lambda o: rng.integers(0, 200, (len(o), 1)), 64,
                                     seed=7)
    print(f"offline FLAIR {learnt:.2f}, random {random_return:.2f}, training {seconds:.1f} s")
    assert learnt > 2.0 * random_return
