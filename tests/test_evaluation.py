"""Offline evaluation end to end: logs, targets, streaming, bad logs, simulator truth, CLI."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from support.ope import (
    DIM,
    NO_CLICK,
    NUM_ITEMS,
    click_probabilities,
    dot_among_nearest4,
    dot_scores,
    linear_bundle,
    log_columns,
    nearest_among_dot4,
    neg_l2_scores,
    world,
)

from flair_rec.errors import LogError
from flair_rec.evaluation.metrics import RankingMetrics
from flair_rec.evaluation.streaming import EvaluationConfig, evaluate_log, evaluate_table
from flair_rec.evaluation.targets import ScoringTarget
from flair_rec.logs import DecisionLogWriter, decision_batch, iter_decision_batches
from flair_rec.propensity import sample_slates


def _write(directory, columns, rows_per_part=1_000):
    with DecisionLogWriter(directory, rows_per_part=rows_per_part, row_group_size=250) as writer:
        writer.write(columns)
    return directory


def _truth(target, states, reps, m):
    """The target's exact expected reward on the logged states (m = 1: closed form)."""
    cands = target.candidates(states, m)
    greedy_value = click_probabilities(states, reps, cands.greedy).sum(axis=1)
    if target.epsilon == 0:
        return greedy_value.mean()
    assert m == 1 and target.pool == "catalog"
    every = np.exp(states @ reps.T)
    mean_value = (every / (np.exp(NO_CLICK) + every)).mean(axis=1)
    return ((1 - target.epsilon) * greedy_value + target.epsilon * mean_value).mean()


TARGETS = [
    ("dot", dot_scores, 0.0),
    ("nearest", neg_l2_scores, 0.0),
    ("dot-eps", dot_scores, 0.3),
    ("nearest-eps", neg_l2_scores, 0.2),
]


@pytest.mark.parametrize(("name", "score", "epsilon"), TARGETS, ids=[t[0] for t in TARGETS])
def test_estimators_land_within_three_standard_errors(tmp_path, name, score, epsilon):
    rng, reps = world(1)
    columns = log_columns(rng, reps, 20_000, 1)
    log_dir = _write(tmp_path / "log", columns, rows_per_part=5_000)
    target = ScoringTarget(score, representations=reps, state_dim=DIM, k=10, epsilon=epsilon)
    truth = _truth(target, columns["state"], reps, 1)
    report = evaluate_log(log_dir, target, EvaluationConfig(
        estimators=("ips", "snips", "dm", "dr"), batch_size=4_096))
    assert report.num_decisions == 20_000
    for estimator in ("ips", "snips", "dr"):
        est = report.estimates[estimator]
        assert abs(est.value - truth) < 3 * est.stderr, (estimator, est, truth)
        assert est.ess <= 20_000
    # The logging policy's own value is the plain mean reward.
    assert report.logged_value == pytest.approx(columns["reward"].mean())
    # DR has a smaller standard error than IPS thanks to the reward model.
    assert report.estimates["dr"].stderr < report.estimates["ips"].stderr


def test_slate_estimators_on_multinomial_logit_slates(tmp_path):
    rng, reps = world(2)
    m = 2
    # The target re-ranks the logging policy's 4 candidates, so its slates have support.
    columns = log_columns(rng, reps, 30_000, m, epsilon=0.8, pool="candidates", k=4)
    log_dir = _write(tmp_path / "log", columns, rows_per_part=10_000)
    target = ScoringTarget(nearest_among_dot4, representations=reps, state_dim=DIM, k=4,
                           pool="candidates")
    truth = _truth(target, columns["state"], reps, m)
    report = evaluate_log(log_dir, target, EvaluationConfig(
        estimators=("ips", "snips", "dr", "iips", "rips"), batch_size=8_192))
    assert report.slate_size == m
    for estimator in ("ips", "snips", "dr"):
        est = report.estimates[estimator]
        assert abs(est.value - truth) < 3 * est.stderr, (estimator, est, truth)
    # The position-wise estimators trade bias for variance: smaller standard errors.
    assert report.estimates["iips"].stderr < report.estimates["ips"].stderr
    assert report.estimates["rips"].ess > report.estimates["ips"].ess
    # the mean distance between the target's two slate items (on a subsample of each batch)
    slates = target.candidates(columns["state"], m).greedy
    distance = np.linalg.norm(reps[slates[:, 0]].astype(np.float64) - reps[slates[:, 1]],
                              axis=1)
    assert report.metrics["intra_list_diversity"] == pytest.approx(distance.mean(), rel=0.02)


def test_streaming_equals_in_memory(tmp_path):
    rng, reps = world(3)
    columns = log_columns(rng, reps, 3_000, 2, epsilon=0.4)
    log_dir = _write(tmp_path / "log", columns, rows_per_part=500)
    target = ScoringTarget(neg_l2_scores, representations=reps, state_dim=DIM, k=8, epsilon=0.1)
    names = ("ips", "snips", "dm", "dr", "iips", "rips")
    streamed = evaluate_log(log_dir, target, EvaluationConfig(
        estimators=names, bootstrap=30, batch_size=128))
    table = pa.Table.from_batches([decision_batch(columns)])
    whole = evaluate_table(table, target, EvaluationConfig(
        estimators=names, bootstrap=30, batch_size=100_000))
    assert streamed.num_decisions == whole.num_decisions == 3_000
    for name, est in whole.estimates.items():
        other = streamed.estimates[name]
        for field in ("value", "stderr", "ci_low", "ci_high", "ess"):
            assert getattr(other, field) == pytest.approx(getattr(est, field), rel=1e-7,
                                                          abs=1e-12), (name, field)
    for key, value in whole.metrics.items():
        assert streamed.metrics[key] == pytest.approx(value)


def test_expected_representations_match_monte_carlo():
    rng, reps = world(4)
    states = rng.normal(size=(6, DIM)).astype(np.float32)
    for pool in ("candidates", "catalog"):
        target = ScoringTarget(dot_scores, representations=reps, state_dim=DIM, k=5, epsilon=0.4,
                               pool=pool)
        cands = target.candidates(states, 2)
        exact = target.expected_representations(cands, 2)  # (B, m, D)
        draws = 20_000
        sample = sample_slates(np.repeat(cands.candidate_pos, draws, axis=0),
                               np.repeat(cands.candidate_scores, draws, axis=0), m=2,
                               epsilon=0.4, pool=pool, num_items=NUM_ITEMS, rng=rng)
        monte_carlo = reps[sample.slate].reshape(6, draws, 2, DIM).mean(axis=1)
        np.testing.assert_allclose(exact, monte_carlo, atol=0.05)


def test_ranking_metrics_by_hand():
    reps = np.array([[0.0, 0.0], [3.0, 4.0], [0.0, 1.0], [1.0, 0.0]], dtype=np.float32)
    metrics = RankingMetrics(4, reps)
    metrics.update(
        target_slate=np.array([[1, 2], [0, 3]]),
        target_ranking=np.array([[1, 2, 3], [0, 3, 2]]),
        logged_slate=np.array([[2, 0], [1, 2]]),
        clicks=np.array([[1, 0], [0, 0]], dtype=np.int8),
    )
    result = metrics.result()
    assert result["clicked_decisions"] == 1
    assert result["hit_rate"] == 1.0  # item 2 is in the target's slate [1, 2]
    assert result["ndcg"] == pytest.approx(1 / np.log2(3))  # at rank 1 of the ranking
    assert result["coverage"] == 1.0
    # pairs: |(3,4)-(0,1)| = sqrt(18); |(0,0)-(1,0)| = 1
    assert result["intra_list_diversity"] == pytest.approx((np.sqrt(18) + 1) / 2)


# ----------------------------------------------------------------------------- bad logs


@pytest.fixture
def small_log(tmp_path):
    rng, reps = world(5)
    columns = log_columns(rng, reps, 100, 1)
    target = ScoringTarget(dot_scores, representations=reps, state_dim=DIM, k=5)
    return tmp_path, columns, target


def test_missing_or_zero_propensities_are_refused_with_their_count(small_log):
    tmp_path, columns, target = small_log
    pscore = columns["slate_pscore"].astype(object)
    pscore[[3, 7]] = None
    pscore[11] = 0.0
    columns = {**columns, "slate_pscore": list(pscore)}
    log_dir = _write(tmp_path / "log", columns)
    with pytest.raises(LogError, match=r"3 of 100 decisions have missing or zero propensities"):
        evaluate_log(log_dir, target, EvaluationConfig(estimators=("ips",)))
    report = evaluate_log(log_dir, target, EvaluationConfig(estimators=("ips", "dr"),
                                                            skip_missing_pscore=True))
    assert report.num_decisions == 97 and report.num_skipped == 3


def test_state_dimension_mismatch(small_log):
    tmp_path, columns, target = small_log
    columns = {**columns, "state": np.hstack([columns["state"], columns["state"]])}
    log_dir = _write(tmp_path / "log", columns)
    with pytest.raises(LogError, match=r"'state' has 10 values per decision but the policy"):
        evaluate_log(log_dir, target, EvaluationConfig(estimators=("ips",)))


def test_empty_log_and_missing_directory(small_log):
    tmp_path, columns, target = small_log
    empty = tmp_path / "empty"
    empty.mkdir()
    pq.write_table(pa.Table.from_batches([decision_batch(columns)]).slice(0, 0),
                   empty / "part-00000.parquet")
    with pytest.raises(LogError, match="empty"):
        evaluate_log(empty, target, EvaluationConfig(estimators=("ips",)))
    with pytest.raises(LogError, match="does not exist"):
        evaluate_log(tmp_path / "nowhere", target)


def test_missing_column_and_unknown_items(small_log):
    tmp_path, columns, target = small_log
    bad = tmp_path / "bad"
    bad.mkdir()
    table = pa.Table.from_batches([decision_batch(columns)]).drop_columns(["slate_pscore"])
    pq.write_table(table, bad / "part-00000.parquet")
    with pytest.raises(LogError, match="'slate_pscore' is missing"):
        evaluate_log(bad, target)
    slates = columns["slate_ids"].copy()
    slates[5, 0] = NUM_ITEMS + 7
    log_dir = _write(tmp_path / "log", {**columns, "slate_ids": slates})
    with pytest.raises(LogError, match=f"1 logged slate items are not in the policy's catalog "
                                       f"\\(first: item id {NUM_ITEMS + 7} in column "
                                       f"'slate_ids' at row 5 \\(part-00000.parquet\\)\\)"):
        evaluate_log(log_dir, target, EvaluationConfig(estimators=("ips",)))


# ------------------------------------------------------------------ RecSim simulator truth

RECSIM = dict(num_items=30, dim=6, no_click_mass=0.0, score_scale=2.0)


def _recsim_log(tmp_path, *, m, epsilon, pool, k, episodes, seed=0, **env):
    from flair_rec.evaluation.collect import CollectConfig, collect, make_env

    config = CollectConfig(episodes=episodes, epsilon=epsilon, pool=pool, m=m,
                           freeze_interests=True, seed=seed, num_envs=100,
                           env_kwargs={**RECSIM, **env})
    sim = make_env(config, 1)
    reps = sim.action_representations
    state_dim = sim.single_observation_space.shape[0]
    logging = ScoringTarget(neg_l2_scores, representations=reps, state_dim=state_dim, k=k)
    summary = collect(logging, tmp_path / "log", config)
    table = pa.Table.from_batches(list(iter_decision_batches(tmp_path / "log", ["state"])))
    states = np.stack(table.column("state").to_numpy(zero_copy_only=False)).astype(np.float32)
    return summary, sim, reps, state_dim, states


def _recsim_truth(sim, target, states, m):
    """The target's exact expected reward on the logged states (RecSim's choice model)."""
    greedy = target.candidates(states, m).greedy
    value = sim.expected_reward(states, greedy)
    if target.epsilon:
        assert m == 1 and target.pool == "catalog"
        every = sim.model.item_values(states).astype(np.float64).mean(axis=1)  # (B,)
        value = (1 - target.epsilon) * value + target.epsilon * every
    return float(value.mean())


def test_recsim_log_estimators_match_simulator_truth(tmp_path):
    summary, sim, reps, state_dim, states = _recsim_log(
        tmp_path, m=1, epsilon=0.6, pool="catalog", k=5, episodes=400)
    assert summary.decisions == 400 * 20 == len(states)
    best = ScoringTarget(lambda s, r: sim.model.item_values(s), representations=reps,
                         state_dim=state_dim, k=5, name="best-item")
    targets = [
        best,
        ScoringTarget(dot_scores, representations=reps, state_dim=state_dim, k=5, name="dot"),
        ScoringTarget(neg_l2_scores, representations=reps, state_dim=state_dim, k=5, epsilon=0.1,
                      name="logging greedy, eps 0.1"),
    ]
    for target in targets:
        truth = _recsim_truth(sim, target, states, 1)
        report = evaluate_log(tmp_path / "log", target, EvaluationConfig(
            estimators=("ips", "snips", "dm", "dr")))
        for estimator in ("ips", "snips", "dr"):
            est = report.estimates[estimator]
            assert abs(est.value - truth) < 3 * est.stderr, (target.name, estimator, est, truth)
    # The best-item policy beats the logging policy, and the estimate says so.
    assert report.logged_value < _recsim_truth(sim, best, states, 1)


@pytest.mark.parametrize("choice_model", ["mnl", "cascade"])
def test_recsim_slate_estimators(tmp_path, choice_model):
    m = 2
    summary, sim, reps, state_dim, states = _recsim_log(
        tmp_path, m=m, epsilon=0.8, pool="candidates", k=4, episodes=500,
        choice_model=choice_model)
    # dot-product order among the logging policy's 4 candidates
    target = ScoringTarget(dot_among_nearest4, representations=reps, state_dim=state_dim, k=4,
                           pool="candidates")
    truth = _recsim_truth(sim, target, states, m)
    report = evaluate_log(tmp_path / "log", target, EvaluationConfig(
        estimators=("ips", "snips", "dr", "iips", "rips")))
    for estimator in ("ips", "snips", "dr"):
        est = report.estimates[estimator]
        assert abs(est.value - truth) < 3 * est.stderr, (estimator, est, truth)
    assert 0.0 <= report.metrics["hit_rate"] <= 1.0


# ---------------------------------------------------------------------------------- CLI


def test_cli_collect_and_evaluate_a_bundle(tmp_path):
    import json

    from typer.testing import CliRunner

    from flair_rec.cli.main import app
    from flair_rec.evaluation.collect import CollectConfig, make_env
    from flair_rec.evaluation.targets import BundleTarget

    sim = make_env(CollectConfig(), 1)  # the default 10k-item RecSim: the bundle's catalog
    state_dim = sim.single_observation_space.shape[0]
    bundle = linear_bundle(tmp_path / "bundle", sim.action_representations, state_dim)
    runner = CliRunner()
    log_dir = tmp_path / "log"
    result = runner.invoke(app, ["collect", str(bundle), "--env", "recsim", "--episodes", "30",
                                 "--epsilon", "0.5", "--pool", "candidates",
                                 "--freeze-interests", "--seed", "3", "--out", str(log_dir)])
    assert result.exit_code == 0, result.output
    assert "wrote 600 decisions (30 episodes, 1 parts)" in result.output
    out = tmp_path / "report.json"
    result = runner.invoke(app, ["evaluate", "--logs", str(log_dir), "--policy", str(bundle),
                                 "--estimators", "ips,snips,dm,dr", "--bootstrap", "20",
                                 "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert "SNIPS" in result.output and "logging policy" in result.output
    report = json.loads(out.read_text())
    assert report["num_decisions"] == 600
    assert set(report["estimates"]) == {"ips", "snips", "dm", "dr"}
    # The deterministic bundle's truth on the logged states, from the simulator.
    table = pa.Table.from_batches(list(iter_decision_batches(log_dir, ["state"])))
    states = np.stack(table.column("state").to_numpy(zero_copy_only=False)).astype(np.float32)
    target = BundleTarget(bundle)
    truth = sim.expected_reward(states, target.candidates(states, 1).greedy).mean()
    for name in ("ips", "snips", "dr"):
        est = report["estimates"][name]
        assert abs(est["value"] - truth) < 3 * est["stderr"] + 1e-9, (name, est, truth)
        assert est["ci_low"] <= est["value"] <= est["ci_high"]


def test_cli_bad_logs_are_one_line_errors(tmp_path, capsys):
    from flair_rec.cli.main import main

    rng, reps = world(6)
    bundle = linear_bundle(tmp_path / "bundle", reps, DIM)
    columns = log_columns(rng, reps, 100, 1)
    cases = [
        ({**columns, "slate_pscore": np.zeros(100)}, 1,
         "100 of 100 decisions have missing or zero propensities"),
        ({**columns, "state": columns["state"][:, :3]}, 1,
         "column 'state' has 3 values per decision but the policy"),
    ]
    for number, (bad, code, message) in enumerate(cases):
        log_dir = _write(tmp_path / f"log{number}", bad)
        with pytest.raises(SystemExit) as exit_info:
            main(["evaluate", "--logs", str(log_dir), "--policy", str(bundle)])
        assert exit_info.value.code == code
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: ") and message in err and "\n" not in err, err
    with pytest.raises(SystemExit) as exit_info:
        main(["evaluate", "--logs", str(tmp_path / "log0"), "--policy", str(tmp_path / "none")])
    assert exit_info.value.code == 2
    assert "--policy" in capsys.readouterr().err


def test_bundle_target_in_chunks_equals_one_call(tmp_path):
    from flair_rec.evaluation.targets import BundleTarget

    rng, reps = world(4)
    bundle = linear_bundle(tmp_path / "bundle", reps, DIM)
    states = rng.normal(size=(50, DIM)).astype(np.float32)
    whole = BundleTarget(bundle).candidates(states, 2)
    chunked = BundleTarget(bundle, chunk_rows=7).candidates(states, 2)
    for name in ("candidate_pos", "candidate_scores", "greedy"):
        np.testing.assert_array_equal(getattr(chunked, name), getattr(whole, name))
    assert whole.greedy.shape == (50, 2)


def test_read_ahead_keeps_order_raises_and_stops_early():
    import threading

    from flair_rec.evaluation.slices import read_ahead

    assert list(read_ahead(iter(range(50)), 2)) == list(range(50))

    def failing():
        yield 1
        raise ValueError("bad part")

    reader = read_ahead(failing(), 2)
    assert next(reader) == 1
    with pytest.raises(ValueError, match="bad part"):
        next(reader)
    produced = []

    def endless():
        while True:
            produced.append(len(produced))
            yield produced[-1]

    reader = read_ahead(endless(), 2)
    assert [next(reader) for _ in range(3)] == [0, 1, 2]
    reader.close()  # joins the reader thread
    assert not any(t.name == "decision-log-reader" for t in threading.enumerate())
    assert len(produced) <= 3 + 2 + 1  # consumed + buffered + the one being put


def test_a_log_of_mixed_slate_sizes_evaluates_each_decision_with_its_own_m(tmp_path):
    """A served log holds requests of several m: every estimate over the mixed log is the
    decision-weighted mean of the estimates over its one-size parts (same rows, same
    target); the reward model is fitted on all of them."""
    rng, reps = world(5)
    parts = {m: log_columns(rng, reps, n, m) for m, n in ((1, 600), (3, 400), (2, 500))}
    with DecisionLogWriter(tmp_path / "mixed", rows_per_part=700, row_group_size=250) as writer:
        for columns in parts.values():
            writer.write(columns)
    target = ScoringTarget(dot_scores, representations=reps, state_dim=DIM, k=10, epsilon=0.2)
    names = ("ips", "snips", "iips", "rips")
    mixed = evaluate_log(tmp_path / "mixed", target, EvaluationConfig(estimators=(*names, "dr"),
                                                                      batch_size=512))
    assert mixed.num_decisions == 1500 and mixed.slate_sizes == [1, 2, 3]
    alone = {m: evaluate_log(_write(tmp_path / f"m{m}", columns), target,
                             EvaluationConfig(estimators=names)) for m, columns in parts.items()}
    for name in ("ips", "iips", "rips"):
        expected = sum(len(parts[m]["reward"]) * alone[m].estimates[name].value
                       for m in parts) / 1500
        assert mixed.estimates[name].value == pytest.approx(expected, rel=1e-10), name
    assert np.isfinite(mixed.estimates["dr"].value)
