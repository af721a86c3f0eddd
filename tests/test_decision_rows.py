"""One decision-row builder (``flair_rec.logs.decision_rows``): the same decision logged
through training's, the server's and offline collection's paths gives the same columns,
and the builder's own rules (positions -> ids and keys, padding, rows, broadcasting)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pyarrow as pa
import pytest

from flair_rec.item_keys import KeyMap
from flair_rec.logs import (
    DECISION_SCHEMA,
    DecisionLogWriter,
    decision_batch,
    decision_rows,
    open_decisions,
)
from flair_rec.propensity import sample_slates

NUM_ITEMS, K, M, B, STATE_DIM = 12, 4, 2, 3, 5
ITEM_IDS = 1000 + 7 * np.arange(NUM_ITEMS, dtype=np.int64)
KEYS = KeyMap(np.asarray([f"sku-{i}" for i in ITEM_IDS], dtype=object))
EPSILON = 0.3
RUN_ID, POLICY_VERSION, INDEX_VERSION = "run-1", "run-1@7", "catalog-sha"

# what every writer takes from the decision itself
FROM_DECISION = ["run_id", "policy_version", "index_version", "state", "candidate_ids",
                 "candidate_scores", "slate_ids", "slate_pscore", "pscore_item_position",
                 "pscore_cascade", "epsilon", "query_noise", "slate_keys", "candidate_keys"]
# ... and what the simulators add (the server does not see the user's response)
FROM_ENV = ["episode_id", "step", "env_index", "clicks", "reward", "terminated", "truncated"]
SERVED = ["request_id", "user_id", "session_id"]


def _decision(seed: int = 0) -> SimpleNamespace:
    """B decisions over catalog positions: candidates, an epsilon-mixing slate with its exact
    propensities, and the simulator's response."""
    rng = np.random.default_rng(seed)
    candidates = np.stack([rng.permutation(NUM_ITEMS)[:K] for _ in range(B)]).astype(np.int64)
    scores = rng.normal(size=(B, K)).astype(np.float32)
    sample = sample_slates(candidates, scores, m=M, epsilon=EPSILON, pool="catalog",
                           num_items=NUM_ITEMS, rng=rng)
    return SimpleNamespace(
        states=rng.uniform(-1, 1, (B, STATE_DIM)).astype(np.float32), candidates=candidates,
        scores=scores, sample=sample, clicks=(rng.random((B, M)) < 0.3).astype(np.int8),
        rewards=rng.random(B), terminated=np.array([False, True, False]),
        truncated=np.array([False, False, True]), episode_ids=np.arange(B, dtype=np.int64),
        steps=np.array([4, 0, 9], dtype=np.int64))


def _collect_path(tmp_path, d: SimpleNamespace) -> pa.Table:
    from flair_rec.evaluation.collect import CollectConfig, _Collection
    from flair_rec.training.rollout import RolloutStep

    policy = SimpleNamespace(item_ids=ITEM_IDS, item_keys=KEYS, num_items=NUM_ITEMS)
    provenance = {"run_id": RUN_ID, "policy_version": POLICY_VERSION,
                  "index_version": INDEX_VERSION}
    with DecisionLogWriter(tmp_path / "collect") as writer:
        log = _Collection(policy, CollectConfig(m=M, epsilon=EPSILON), writer, provenance, B,
                          None)
        cands = SimpleNamespace(candidate_pos=d.candidates, candidate_scores=d.scores)
        log.on_step(RolloutStep(d.states, (cands, d.sample), d.rewards, d.terminated,
                                d.truncated, {"clicks": d.clicks}, np.ones(B, dtype=bool),
                                d.steps))
    return open_decisions(tmp_path / "collect").to_table()


def _training_path(tmp_path, d: SimpleNamespace) -> pa.Table:
    pytest.importorskip("torch")
    from flair_rec.config import resolve_config
    from flair_rec.spec import Decision
    from flair_rec.training import Trainer
    from flair_rec.training.recorder import DecisionRecorder

    config = resolve_config("recsim", agent="flair", steps=8, seed=0, sets=[
        f"env.num_items={NUM_ITEMS}", f"env.dim={STATE_DIM}", f"env.slate_size={M}",
        "num_envs=1", "eval_envs=1", "eval_episodes=1", "reference_episodes=0",
        "warmup_steps=0", "checkpoint_every=0", "eval_every=0", "diagnostics=false",
        f"agent.k={K}", "agent.exploration_pool=catalog", "agent.actor_hidden=[8]",
        "agent.critic_hidden=[8]", "agent.selection_hidden=[8]", "agent.encoder_dim=4"])
    trainer = Trainer(config, tmp_path / "run")
    try:
        # the run's catalog, ids and version, as its decision recorder writes them
        s = d.sample
        decision = Decision(actions=s.slate, queries=None, candidate_ids=d.candidates,
                            candidate_scores=d.scores, slate_pscore=s.slate_pscore,
                            pscore_item_position=s.pscore_item_position,
                            pscore_cascade=s.pscore_cascade, epsilon=EPSILON)
        recorder = DecisionRecorder(tmp_path / "run" / "slates", spec=trainer.spec,
                                    run_id=RUN_ID, index_version=INDEX_VERSION,
                                    item_ids=ITEM_IDS, key_map=KEYS, rows_per_part=1000)
        recorder.record(decision, obs=d.states, rewards=d.rewards, terminated=d.terminated,
                        truncated=d.truncated, info={"clicks": d.clicks},
                        valid=np.ones(B, dtype=bool), episode_ids=d.episode_ids,
                        steps=d.steps, global_step=7)
        recorder.close()
    finally:
        trainer.close()
    return open_decisions(tmp_path / "run" / "slates").to_table()


def _serving_path(tmp_path, d: SimpleNamespace) -> pa.Table:
    pytest.importorskip("fastapi")
    from flair_rec.serving.recommender import Recommendation
    from flair_rec.serving.served_log import decision_log, served_rows

    # the log keeps bundle positions and looks their ids and keys up when it writes
    recommender = SimpleNamespace(item_keys=KEYS, item_ids=ITEM_IDS,
                                  key_lists=lambda rows: KEYS.ragged_lists(rows))
    manifest = SimpleNamespace(run_id=RUN_ID, policy_version=POLICY_VERSION,
                               index_version=INDEX_VERSION)
    s = d.sample
    rec = Recommendation(item_ids=ITEM_IDS[s.slate], scores=np.zeros((B, M), np.float32),
                         candidate_ids=ITEM_IDS[d.candidates], candidate_scores=d.scores,
                         slate_pscore=s.slate_pscore, pscore_item_position=s.pscore_item_position,
                         epsilon=EPSILON, pscore_cascade=s.pscore_cascade,
                         item_positions=s.slate, candidate_positions=d.candidates)
    log = decision_log(tmp_path / "served", epsilon=EPSILON, flush_seconds=3600)
    log.add(lambda now: served_rows(now, d.states, rec, [f"req-{b}" for b in range(B)],
                                    "user-1", None, request_number=7, served=SimpleNamespace(
                                        manifest=manifest, recommender=recommender)), B)
    log.close()  # flushes
    return open_decisions(tmp_path / "served").to_table()


def test_the_three_writers_log_one_decision_alike(tmp_path):
    d = _decision()
    collected = _collect_path(tmp_path, d)
    trained = _training_path(tmp_path, d)
    served = _serving_path(tmp_path, d)
    for table in (collected, trained, served):
        assert table.schema.equals(DECISION_SCHEMA) and table.num_rows == B
        assert table.column("timestamp").null_count == 0
    for name in FROM_DECISION:
        assert trained.column(name).equals(collected.column(name)), name
        assert served.column(name).equals(collected.column(name)), name
    for name in FROM_ENV:
        assert trained.column(name).equals(collected.column(name)), name
    for name in SERVED:
        assert collected.column(name).null_count == trained.column(name).null_count == B, name
    # the values themselves: the decision's, in the catalog's ids
    s = d.sample
    assert collected.column("slate_ids").to_pylist() == ITEM_IDS[s.slate].tolist()
    assert collected.column("slate_keys").to_pylist() == [[f"sku-{i}" for i in row]
                                                          for row in ITEM_IDS[s.slate]]
    assert collected.column("candidate_ids").to_pylist() == ITEM_IDS[d.candidates].tolist()
    assert collected.column("pscore_cascade").to_pylist() == s.pscore_cascade.tolist()
    assert collected.column("step").to_pylist() == d.steps.tolist()
    # the server: the request's rows, no response yet
    assert served.column("step").to_pylist() == [0] * B
    assert served.column("env_index").to_pylist() == list(range(B))
    assert served.column("request_id").to_pylist() == ["req-0", "req-1", "req-2"]
    assert served.column("user_id").to_pylist() == ["user-1"] * B
    assert served.column("session_id").null_count == B
    for name in ("clicks", "reward", "terminated", "truncated"):
        assert served.column(name).null_count == B, name


def test_builder_rules_padding_rows_and_scalars():
    positions = np.array([[3, -1], [0, 1], [2, -1]])
    columns = decision_rows(
        rows=np.array([0, 2]), state=np.zeros((3, 2, 2)), run_id="r", policy_version="p",
        index_version="i", episode_id=np.array([5, 6, 7]), step=np.array([0, 1, 2]),
        env_index=np.arange(3), timestamp=1.5, epsilon=0.25, slate=positions[:, :1],
        candidates=positions, candidate_scores=np.array([[1.0, -np.inf]] * 3),
        item_ids=ITEM_IDS, item_keys=KEYS)
    assert columns["state"].shape == (2, 4) and columns["state"].dtype == np.float32
    assert columns["candidate_ids"].tolist() == [[ITEM_IDS[3], -1], [ITEM_IDS[2], -1]]
    assert columns["candidate_keys"].to_pylist() == [[f"sku-{ITEM_IDS[3]}", None],
                                                     [f"sku-{ITEM_IDS[2]}", None]]
    assert columns["slate_ids"].tolist() == [[ITEM_IDS[3]], [ITEM_IDS[2]]]
    assert columns["episode_id"].tolist() == [5, 7] and columns["step"].dtype == np.int32
    assert columns["epsilon"].tolist() == [0.25, 0.25] and columns["query_noise"].tolist() == [0, 0]
    assert "clicks" not in columns and "request_id" not in columns  # null when not given
    batch = decision_batch(columns)
    assert batch.num_rows == 2 and batch.column("timestamp").null_count == 0
    assert batch.column("candidate_scores").to_pylist() == [[1.0, -np.inf]] * 2
    with pytest.raises(ValueError, match="keys come from item_keys"):
        decision_rows(state=np.zeros((1, 1)), run_id="r", policy_version="p",
                      index_version="i", episode_id=0, step=0, env_index=0, timestamp=0.0,
                      epsilon=0.0, slate=[[0]], item_ids=ITEM_IDS, slate_keys=[["x"]])
