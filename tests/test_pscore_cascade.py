"""``pscore_cascade`` (P(slate[:j+1]) under the logging policy) in every decision log:
training, ``flair-rec collect`` and ``flair-rec serve``; recomputed independently here."""

from __future__ import annotations

import signal

import numpy as np
import pyarrow as pa
import pytest

from flair_rec.logs import open_decisions
from flair_rec.propensity import prefix_probabilities, uniform_prefix_probabilities


def _check_cascade(table: pa.Table, m: int) -> np.ndarray:
    """Every row with a slate_pscore has a non-increasing cascade ending in slate_pscore."""
    has_pscore = table.filter(table["slate_pscore"].is_valid())
    assert has_pscore.num_rows > 0
    assert has_pscore["pscore_cascade"].null_count == 0
    cascade = np.array(has_pscore["pscore_cascade"].to_pylist(), dtype=np.float64)
    assert cascade.shape == (has_pscore.num_rows, m)
    np.testing.assert_allclose(cascade[:, -1], has_pscore["slate_pscore"].to_numpy(), rtol=1e-12)
    assert (np.diff(cascade, axis=1) <= 0).all() and (cascade > 0).all() and (cascade <= 1).all()
    return cascade


@pytest.mark.parametrize(("agent", "pool"), [("flair", "candidates"), ("dqn-oracle", "catalog")])
def test_training_logs_exact_prefix_propensities(tmp_path, agent, pool):
    from support.settings import TINY

    from flair_rec.config import resolve_config
    from flair_rec.training import train

    sets = TINY + ["env.slate_size=2", "agent.query_noise_start=0.0", "agent.query_noise_end=0.0",
                   f"agent.exploration_pool={pool}", "agent.epsilon_start=0.5",
                   "agent.epsilon_end=0.5", "eval_every=0", "reference_episodes=0"]
    from flair_rec.config import agent_sets

    train(resolve_config("recsim", agent=agent, sets=agent_sets(agent, sets), steps=160,
                         seed=0), tmp_path / "run")
    table = open_decisions(tmp_path / "run" / "slates").to_table()
    cascade = _check_cascade(table, 2)
    warmup = ~np.asarray(table["candidate_ids"].is_valid())
    np.testing.assert_allclose(cascade[warmup], uniform_prefix_probabilities(200, 2, warmup.sum()))
    acted = table.filter(pa.array(~warmup))
    ids = np.array(acted["candidate_ids"].to_pylist())  # the run's item ids are its positions
    scores = np.array(acted["candidate_scores"].to_pylist(), dtype=np.float32)
    slates = np.array(acted["slate_ids"].to_pylist())
    epsilon = acted["epsilon"].to_numpy()  # 0.5 while training, 0 in the final evaluation
    assert set(np.round(epsilon, 6)) <= {0.0, 0.5} and (epsilon > 0).any()
    for eps in np.unique(epsilon):
        rows = epsilon == eps
        expected = prefix_probabilities(slates[rows], ids[rows], scores[rows], epsilon=float(eps),
                                        pool=pool, num_items=200)
        np.testing.assert_allclose(cascade[~warmup][rows], expected, rtol=1e-12)


def test_collect_logs_exact_prefix_propensities(tmp_path):
    from flair_rec.evaluation.collect import CollectConfig, collect, make_env
    from flair_rec.evaluation.targets import ScoringTarget

    config = CollectConfig(episodes=20, epsilon=0.4, pool="catalog", m=3, num_envs=10,
                           env_kwargs=dict(num_items=30, dim=6))
    sim = make_env(config, 1)
    reps = sim.action_representations
    logging = ScoringTarget(lambda s, r: s @ r.T, representations=reps,
                            state_dim=sim.single_observation_space.shape[0], k=5)
    collect(logging, tmp_path / "log", config)
    table = open_decisions(tmp_path / "log").to_table()
    cascade = _check_cascade(table, 3)
    expected = prefix_probabilities(
        np.array(table["slate_ids"].to_pylist()), np.array(table["candidate_ids"].to_pylist()),
        np.array(table["candidate_scores"].to_pylist(), dtype=np.float32), epsilon=0.4,
        pool="catalog", num_items=30)
    np.testing.assert_allclose(cascade, expected, rtol=1e-6)  # scores logged as float32


def test_served_decisions_log_exact_prefix_propensities(tmp_path):
    pytest.importorskip("torch")
    import httpx
    from support.bundles import STATE_DIM, make_tiny_bundle, random_states
    from support.server import free_port, start_server, wait_healthy

    path, *_ = make_tiny_bundle(tmp_path / "bundle", m=2)
    port, log_dir = free_port(), tmp_path / "log"
    process = start_server(path, "--port", port, "--log-dir", log_dir, "--epsilon", 0.3,
                           "--seed", 1)
    base = f"http://127.0.0.1:{port}"
    try:
        wait_healthy(base, process)
        states = random_states(40, seed=3)
        for m in (1, 3):
            response = httpx.post(f"{base}/v1/recommend",
                                  json={"states": states.tolist(), "m": m}, timeout=30)
            assert response.status_code == 200, response.text
        process.send_signal(signal.SIGTERM)
        process.wait(timeout=30)
    finally:
        if process.poll() is None:
            process.kill()
    table = open_decisions(log_dir).to_table()
    assert table.num_rows == 80 and STATE_DIM == len(table["state"][0])
    for m in (1, 3):
        rows = table.filter(pa.compute.equal(pa.compute.list_value_length(table["slate_ids"]), m))
        cascade = _check_cascade(rows, m)
        # the bundle's item ids are its positions; padded candidates were not logged
        width = max(len(c) for c in rows["candidate_ids"].to_pylist())
        ids = np.array([c + [-1] * (width - len(c)) for c in rows["candidate_ids"].to_pylist()])
        scores = np.array([s + [-np.inf] * (width - len(s))
                           for s in rows["candidate_scores"].to_pylist()], dtype=np.float32)
        expected = prefix_probabilities(np.array(rows["slate_ids"].to_pylist()), ids, scores,
                                        epsilon=0.3, pool="catalog", num_items=200)
        np.testing.assert_allclose(cascade, expected, rtol=1e-6)
