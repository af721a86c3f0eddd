"""Exact slate estimators (RIPS from logged prefix propensities, Cascade-DR), run folders as
policies, impossible logs, weight diagnostics, bootstrap vs normal intervals."""

from __future__ import annotations

import itertools
import json
import math

import numpy as np
import pyarrow as pa
import pytest
from support.ope import dot_among_nearest4, neg_l2_scores

from flair_rec.errors import LogError, UsageError
from flair_rec.evaluation.accumulators import evaluate_arrays
from flair_rec.evaluation.estimators import estimator_terms
from flair_rec.evaluation.streaming import EvaluationConfig, evaluate_log, evaluate_table
from flair_rec.evaluation.targets import ScoringTarget
from flair_rec.logs import DecisionLogWriter, decision_batch, iter_decision_batches
from flair_rec.propensity import (
    conditional_expectations,
    prefix_probabilities,
    sample_slates,
    slate_probability,
)

# ------------------------------------------------------------------ an enumerable world

N_SMALL, M_SMALL = 5, 3


def _cascade_clicks(attraction: np.ndarray, slates: np.ndarray) -> np.ndarray:
    """Expected click at each position of a cascade: reach_j * q(item_j). (B, m)"""
    q = attraction[np.arange(len(slates))[:, None], slates]  # (B, m)
    reach = np.ones_like(q)
    reach[:, 1:] = np.cumprod(0.8 * (1.0 - q[:, :-1]), axis=1)
    return reach * q


@pytest.mark.parametrize("target_epsilon", [0.0, 0.3])
def test_rips_and_cascade_dr_equal_the_exact_expectation(target_epsilon):
    """Enumerate every ordered slate: E_pi0[estimator] = the target's value, exactly.

    Logging: epsilon-mixing over the catalog (its pscore_cascade as sample_slates logs it);
    target: another scoring rule, deterministic or epsilon-greedy; rewards follow a cascade
    (the click at j depends on the items above). RIPS and Cascade-DR (with an arbitrary
    per-position model) are unbiased; IIPS is not.
    """
    rng = np.random.default_rng(0)
    contexts = 3
    reps = rng.normal(size=(N_SMALL, 2)).astype(np.float32)
    states = rng.normal(size=(contexts, 2)).astype(np.float32)
    attraction = rng.uniform(0.1, 0.7, size=(contexts, N_SMALL))
    logging = ScoringTarget(lambda s, r: s @ r.T, representations=reps, state_dim=2, k=3)
    target = ScoringTarget(lambda s, r: -((s[:, None] - r[None]) ** 2).sum(-1),
                           representations=reps, state_dim=2, k=3, epsilon=target_epsilon)
    slates = np.array(list(itertools.permutations(range(N_SMALL), M_SMALL)), dtype=np.int64)
    # every (context, slate) pair, context-major
    context = np.repeat(np.arange(contexts), len(slates))
    all_slates = np.tile(slates, (contexts, 1))
    logged_cands = logging.candidates(states[context], M_SMALL)
    logging_kwargs = dict(epsilon=0.5, pool="catalog", num_items=N_SMALL)
    pi0 = slate_probability(all_slates, logged_cands.candidate_pos,
                            logged_cands.candidate_scores, **logging_kwargs)
    cascade = prefix_probabilities(all_slates, logged_cands.candidate_pos,
                                   logged_cands.candidate_scores, **logging_kwargs)
    target_cands = target.candidates(states[context], M_SMALL)
    probabilities = target.probabilities(target_cands, all_slates)
    # the truth, from the target's whole-slate probabilities of every slate
    clicks = _cascade_clicks(attraction[context], all_slates)  # (n, m) expected clicks
    truth = (probabilities.slate * clicks.sum(axis=1)).sum() / contexts
    np.testing.assert_allclose(np.bincount(context, probabilities.slate), 1.0, atol=1e-12)
    # an arbitrary per-position model that depends on the item only: qhat_j(a) = table[a, j]
    table = rng.uniform(0, 1, size=(N_SMALL, M_SMALL))
    qhat_logged = table[all_slates, np.arange(M_SMALL)]
    expected_table = conditional_expectations(table, all_slates, target_cands.candidate_pos,
                                              target_cands.candidate_scores,
                                              epsilon=target_epsilon, pool="catalog",
                                              num_items=N_SMALL)  # (n, m, m)
    qhat_target = expected_table[:, np.arange(M_SMALL), np.arange(M_SMALL)]
    inputs = dict(reward=clicks.sum(axis=1), position_reward=clicks,
                  weight=probabilities.slate / pi0,
                  position_weight=probabilities.position / np.ones_like(clicks),
                  cascade_weight=probabilities.prefix / cascade,
                  position_reward_hat_logged=qhat_logged,
                  position_reward_hat_target=qhat_target)

    def expectation(name):
        # the reward is a deterministic function of the slate here (expected clicks), which
        # leaves each estimator's expectation over the logged slates unchanged
        num, _, _ = estimator_terms(name, **inputs)
        return (pi0 * num).sum() / contexts

    for name in ("ips", "rips", "cascade-dr"):
        assert expectation(name) == pytest.approx(truth, rel=1e-12, abs=1e-14), name
    # IIPS with the true marginals is biased under a cascade
    marginal_weights = inputs["position_weight"]
    logging_marginals = np.stack([np.bincount(
        context * N_SMALL + all_slates[:, j], pi0, contexts * N_SMALL)[
            context * N_SMALL + all_slates[:, j]] for j in range(M_SMALL)], axis=1)
    inputs["position_weight"] = marginal_weights / logging_marginals
    assert abs(expectation("iips") - truth) > 1e-3


def test_a_stochastic_target_given_by_probabilities_is_estimated_exactly(tmp_path):
    """OBP's form: one item per decision at a page slot, a target given as action_dist
    (per decision, item and slot). Enumerate every (context, slot, item): IPS, DR, Switch-DR
    and DRos (lambda = inf) with an arbitrary model have the target's value as expectation;
    SNIPS's weights have mean 1; the Parquet file form reads the same probabilities."""
    import pyarrow.parquet as pq

    from flair_rec.evaluation.estimators import make_estimators
    from flair_rec.evaluation.stochastic import ProbabilityTarget

    rng = np.random.default_rng(2)
    contexts, items, slots = 3, 5, 3
    reps = rng.normal(size=(items, 2)).astype(np.float32)
    click = rng.uniform(0.05, 0.9, size=(contexts, items, slots))  # E[r | s, a, slot]
    logging = rng.dirichlet(np.ones(items), size=(contexts, slots))  # (C, P, N)
    target = rng.dirichlet(np.ones(items), size=(contexts, slots)).transpose(0, 2, 1)  # (C,N,P)
    grid = np.array(list(itertools.product(range(contexts), range(slots), range(items))))
    context, slot, item = grid.T
    prob_row = logging[context, slot, item] / (contexts * slots)  # P(row) under logging
    states = np.eye(contexts, dtype=np.float32)[context]
    dist = target[context]  # (n, N, P): each row's own context's action_dist
    truth = np.mean([(target[c, :, p] * click[c, :, p]).sum() for c in range(contexts)
                     for p in range(slots)])
    batch = decision_batch({"state": states, "slate_ids": item[:, None],
                            "position": slot.astype(np.int32)})
    rows = np.arange(len(grid))
    forms = {"array": ProbabilityTarget(dist, representations=reps),
             "callable": ProbabilityTarget(lambda r, s: dist[r], representations=reps)}
    pq.write_table(pa.table({"decision": rows[::-1], "probs": dist[::-1].tolist()}),
                   tmp_path / "probs.parquet")
    forms["file"] = ProbabilityTarget(tmp_path / "probs.parquet", representations=reps)
    model = rng.uniform(0, 1, size=(contexts, items, slots))  # an arbitrary reward model
    for form, policy in forms.items():
        cands = policy.candidates_for_log(states, 1, batch, rows=rows, slots=slot[:, None])
        probabilities = policy.probabilities(cands, item[:, None])
        np.testing.assert_allclose(probabilities.slate, dist[rows, item, slot], rtol=0,
                                   atol=1e-15, err_msg=form)
        weight = probabilities.slate / logging[context, slot, item]
        expected_model = np.einsum("bn,bn->b", cands.distribution[:, 0, :],
                                   model[context, :, slot])
        inputs = {"reward": click[context, item, slot], "weight": weight,
                  "reward_hat_logged": model[context, item, slot],
                  "reward_hat_target": expected_model}
        for estimator in make_estimators(["ips", "dr", "switch-dr", "dros"]):
            num = estimator.terms(inputs)[0][:, 0]
            assert (prob_row * num).sum() == pytest.approx(truth, rel=1e-12), (form, estimator)
        assert (prob_row * weight).sum() == pytest.approx(1.0, rel=1e-12), form
        assert cands.greedy[:, 0].tolist() == dist[rows, :, slot].argmax(axis=1).tolist()
    # a distribution that does not sum to 1 is refused, naming the decision and slot
    bad = dist.copy()
    bad[4, :, 1] *= 0.9
    with pytest.raises(UsageError, match=r"decision 4 slot 1 sums to 0\.9, expected 1"):
        ProbabilityTarget(bad, representations=reps).candidates_for_log(
            states, 1, batch, rows=rows, slots=np.ones((len(rows), 1), dtype=np.int64))


def _dot_logged(seed, *, num_items, dim, n, k, m, epsilon=0.5):
    """Seeded items and states, and slates of ``m`` sampled by an epsilon-mixing logging policy
    (the top ``k`` by dot product, catalog pool); the generator goes on to draw the clicks."""
    rng = np.random.default_rng(seed)
    reps = rng.normal(size=(num_items, dim)).astype(np.float32)
    states = rng.normal(size=(n, dim)).astype(np.float32)
    logging = ScoringTarget(lambda s, r: s @ r.T, representations=reps, state_dim=dim, k=k)
    cands = logging.candidates(states, m)
    sample = sample_slates(cands.candidate_pos, cands.candidate_scores, m=m, epsilon=epsilon,
                           pool="catalog", num_items=num_items, rng=rng)
    return rng, reps, states, logging, sample


def test_rips_refuses_a_log_without_prefix_propensities(tmp_path):
    _, _, states, logging, sample = _dot_logged(1, num_items=20, dim=3, n=50, k=4, m=2)
    columns = {"state": states, "slate_ids": sample.slate, "slate_pscore": sample.slate_pscore,
               "pscore_item_position": sample.pscore_item_position,
               "clicks": np.zeros((50, 2), dtype=np.int8), "reward": np.zeros(50)}
    with DecisionLogWriter(tmp_path / "log") as writer:
        writer.write(columns)
    config = EvaluationConfig(estimators=("ips", "rips"))
    with pytest.raises(LogError, match=r"rips needs the logged prefix propensities "
                                       r"'pscore_cascade', which this log does not have"):
        evaluate_log(tmp_path / "log", logging, config)
    # IPS and IIPS still evaluate it
    report = evaluate_log(tmp_path / "log", logging, EvaluationConfig(estimators=("ips", "iips")))
    assert report.num_decisions == 50


# ------------------------------------------------------------------ RecSim simulator truth

RECSIM = dict(num_items=30, dim=6, no_click_mass=0.0, score_scale=2.0, choice_model="cascade")


def _target_value(sim, target, states, m):
    """The target's exact expected reward per state, enumerating its slates over its k = 4
    candidates (epsilon-greedy over the candidates, or deterministic). (B,)"""
    cands = target.candidates(states, m)
    if target.epsilon == 0.0:
        return sim.expected_reward(states, cands.greedy)
    value = np.zeros(len(states))
    for order in itertools.permutations(range(4), m):
        slates = cands.candidate_pos[:, list(order)]
        p = slate_probability(slates, cands.candidate_pos, cands.candidate_scores,
                              epsilon=target.epsilon, pool="candidates",
                              num_items=target.num_items)
        value += p * sim.expected_reward(states, slates)
    return value


def test_rips_and_cascade_dr_are_unbiased_on_recsim_cascade_logs(tmp_path):
    """Mean over many collected logs within 3 standard errors of the on-policy value.

    RecSim's cascade choice model with frozen interests (a contextual bandit: the on-policy
    value is the mean expected reward of the target's slates over the simulator's users).
    """
    from flair_rec.evaluation.collect import CollectConfig, collect, make_env

    m, num_logs = 2, 24
    sim = make_env(CollectConfig(env_kwargs=RECSIM, m=m), 1)
    reps = sim.action_representations
    state_dim = sim.single_observation_space.shape[0]
    logging = ScoringTarget(neg_l2_scores, representations=reps, state_dim=state_dim, k=4)
    targets = {
        "greedy": ScoringTarget(dot_among_nearest4, representations=reps, state_dim=state_dim, k=4,
                                pool="candidates"),
        "eps": ScoringTarget(dot_among_nearest4, representations=reps, state_dim=state_dim, k=4,
                             pool="candidates", epsilon=0.2),
    }
    names = ("ips", "iips", "rips", "cascade-dr")
    values = {(t, n): [] for t in targets for n in names}
    truth_terms = {t: [] for t in targets}
    for seed in range(num_logs):
        config = CollectConfig(episodes=30, epsilon=0.6, pool="candidates", m=m,
                               freeze_interests=True, seed=seed, num_envs=30, env_kwargs=RECSIM)
        collect(logging, tmp_path / f"log{seed}", config)
        table = pa.Table.from_batches(list(iter_decision_batches(tmp_path / f"log{seed}",
                                                                 ["state"])))
        states = np.stack(table.column("state").to_numpy(zero_copy_only=False)).astype(
            np.float32)
        for key, target in targets.items():
            truth_terms[key].append(_target_value(sim, target, states, m))
            report = evaluate_log(tmp_path / f"log{seed}", target, EvaluationConfig(
                estimators=names, reservoir_size=2_000, seed=seed))
            for name in names:
                values[key, name].append(report.estimates[name].value)
    for key in targets:
        on_policy = float(np.concatenate(truth_terms[key]).mean())
        for name in ("ips", "rips", "cascade-dr"):
            estimates = np.asarray(values[key, name])
            stderr = estimates.std(ddof=1) / np.sqrt(num_logs)
            assert abs(estimates.mean() - on_policy) < 3 * stderr, (key, name, estimates.mean(),
                                                                   on_policy, stderr)
        # exact prefix weights buy variance: RIPS and Cascade-DR beat whole-slate IPS
        assert np.std(values[key, "rips"]) < np.std(values[key, "ips"])
        assert np.std(values[key, "cascade-dr"]) < np.std(values[key, "ips"])


def test_cascade_dr_is_dr_for_single_items(tmp_path):
    rng, reps, states, _, sample = _dot_logged(3, num_items=40, dim=4, n=3_000, k=5, m=1)
    p = 1 / (1 + np.exp(-(states * reps[sample.slate[:, 0]]).sum(axis=1)))
    clicks = (rng.random(3_000) < p).astype(np.int8)[:, None]
    table = pa.Table.from_batches([decision_batch({
        "state": states, "slate_ids": sample.slate, "slate_pscore": sample.slate_pscore,
        "pscore_item_position": sample.pscore_item_position,
        "pscore_cascade": sample.pscore_cascade, "clicks": clicks,
        "reward": clicks[:, 0].astype(np.float64)})])
    target = ScoringTarget(lambda s, r: -(s @ r.T), representations=reps, state_dim=4, k=5,
                           epsilon=0.2)
    report = evaluate_table(table, target, EvaluationConfig(
        estimators=("dr", "rips", "cascade-dr", "ips"), batch_size=1_000))
    estimates = report.estimates
    assert estimates["cascade-dr"].value == pytest.approx(estimates["dr"].value, rel=1e-9)
    assert estimates["cascade-dr"].stderr == pytest.approx(estimates["dr"].stderr, rel=1e-9)
    assert estimates["rips"].value == pytest.approx(estimates["ips"].value, rel=1e-12)


# ------------------------------------------------------------------ weights and intervals


def test_weight_diagnostics_and_the_few_decisions_warning(tmp_path):
    rng = np.random.default_rng(4)
    n = 20_000
    reward = rng.random(n)
    logging_p = np.full(n, 0.5)
    weight = np.zeros(n)
    weight[:50] = 1.0 / 0.5 * 40  # 50 decisions carry everything
    estimates = evaluate_arrays(["ips", "snips", "dm"], reward=reward, weight=weight,
                                reward_hat_target=np.zeros(n))
    ips = estimates["ips"]
    assert ips.zero_weight_share == pytest.approx(1 - 50 / n)
    assert ips.max_weight == pytest.approx(80.0)
    assert ips.ess == pytest.approx(50.0)
    assert estimates["dm"].zero_weight_share is None and estimates["dm"].max_weight is None
    from flair_rec.evaluation.streaming import _warnings

    lines = _warnings(estimates, n)
    assert len(lines) == 1 and "ips, snips rest on few decisions" in lines[0]
    assert "effective sample size 50.0 of 20,000 decisions" in lines[0]
    assert _warnings(evaluate_arrays(["ips"], reward=reward, weight=logging_p * 2), n) == []


def test_bootstrap_and_normal_intervals_agree_on_a_large_log():
    n = 100_000
    rng, reps, states, _, sample = _dot_logged(5, num_items=200, dim=5, n=n, k=10, m=1,
                                               epsilon=0.6)
    p = 1 / (1 + np.exp(-(states * reps[sample.slate[:, 0]]).sum(axis=1)))
    clicks = (rng.random(n) < p).astype(np.int8)[:, None]
    table = pa.Table.from_batches([decision_batch({
        "state": states, "slate_ids": sample.slate, "slate_pscore": sample.slate_pscore,
        "pscore_item_position": sample.pscore_item_position,
        "pscore_cascade": sample.pscore_cascade, "clicks": clicks,
        "reward": clicks[:, 0].astype(np.float64)})])
    target = ScoringTarget(lambda s, r: s @ r.T, representations=reps, state_dim=5, k=10,
                           epsilon=0.1)
    names = ("ips", "snips", "dr")
    normal = evaluate_table(table, target, EvaluationConfig(estimators=names, batch_size=16_384,
                                                            seed=3))
    boot = evaluate_table(table, target, EvaluationConfig(estimators=names, bootstrap=400,
                                                          batch_size=16_384, seed=3))
    for name in names:
        a, b = normal.estimates[name], boot.estimates[name]
        assert a.value == b.value
        width = a.ci_high - a.ci_low
        # quantiles of 400 replicates: about 0.07 of the width of noise; 0.15 is 2 sigma
        assert abs(b.ci_low - a.ci_low) < 0.15 * width, (name, a, b)
        assert abs(b.ci_high - a.ci_high) < 0.15 * width, (name, a, b)
        assert b.ci_low < b.value < b.ci_high


def test_bootstrap_replicates_do_not_depend_on_the_batches():
    from flair_rec.evaluation.accumulators import EstimatorSuite, bootstrap_weights

    rng = np.random.default_rng(6)
    n = 5_000
    reward, weight = rng.random(n), rng.exponential(size=n)
    whole = EstimatorSuite(["ips", "snips"], num_bootstrap=50, seed=9)
    whole.update(reward=reward, weight=weight)
    pieces = [EstimatorSuite(["ips", "snips"], num_bootstrap=50, seed=9) for _ in range(3)]
    cuts = [0, 1_234, 1_235, n]
    for suite, lo, hi in zip(pieces, cuts[:-1], cuts[1:], strict=True):
        suite.update(rows=np.arange(lo, hi), reward=reward[lo:hi], weight=weight[lo:hi])
    pieces[2].merge(pieces[0])
    pieces[2].merge(pieces[1])
    for name, est in whole.results().items():
        other = pieces[2].results()[name]
        for key in ("value", "stderr", "ci_low", "ci_high", "ess", "max_weight"):
            expected = getattr(est, key)
            assert getattr(other, key) == (None if expected is None
                                           else pytest.approx(expected, rel=1e-12)), (name, key)
    rows = np.array([3, 1_500, 1_501, 4_000])
    np.testing.assert_array_equal(bootstrap_weights(9, rows, 7),
                                  bootstrap_weights(9, np.arange(5_000), 7)[rows])


# ------------------------------------------------------------------ impossible logs (CLI)


def _bundle_and_log(tmp_path, n=200, m=2):
    from support.ope import DIM, linear_bundle, log_columns, world

    rng, reps = world(7)
    bundle = linear_bundle(tmp_path / "bundle", reps, DIM)
    return bundle, log_columns(rng, reps, n, m)


def _write(directory, columns):
    with DecisionLogWriter(directory, rows_per_part=150, row_group_size=50) as writer:
        writer.write(columns)
    return directory


def test_impossible_logs_are_refused_with_column_and_row(tmp_path, capsys):
    from flair_rec.cli.main import main

    bundle, columns = _bundle_and_log(tmp_path)

    def changed(name, row, value, position=None):
        array = np.array(columns[name], dtype=np.float64, copy=True)
        if position is None:
            array[row] = value
        else:
            array[row, position] = value
        return {**columns, name: array}

    def grows():
        cascade = columns["pscore_cascade"].copy()
        cascade[170, 0] = cascade[170, 1] / 2
        return {**columns, "pscore_cascade": cascade}

    cases = [
        (changed("slate_pscore", 42, 1.5), "ips",
         "column 'slate_pscore' row 42 (part-00000.parquet) is 1.5; a probability is between "
         "0 and 1"),
        (changed("slate_pscore", 160, -0.25), "ips",
         "column 'slate_pscore' row 160 (row 10 of part-00001.parquet) is -0.25"),
        (changed("pscore_item_position", 7, 2.0, position=1), "iips",
         "column 'pscore_item_position' row 7 (part-00000.parquet) holds 2.0; a probability"),
        (changed("pscore_cascade", 9, 1.25, position=0), "rips",
         "column 'pscore_cascade' row 9 (part-00000.parquet) holds 1.25"),
        (grows(), "rips", "column 'pscore_cascade' row 170 (row 20 of part-00001.parquet) grows "
                          "along the slate"),
        (changed("pscore_cascade", 3, columns["pscore_cascade"][3, 1] / 2, position=1), "rips",
         "column 'pscore_cascade' row 3 (part-00000.parquet) ends in"),
        (changed("reward", 77, math.inf), "ips",
         "column 'reward' row 77 (part-00000.parquet) is inf; rewards must be finite"),
        (changed("reward", 5, math.nan), "dr", "column 'reward' row 5 (part-00000.parquet) is nan"),
    ]
    for number, (bad, estimators, message) in enumerate(cases):
        log_dir = _write(tmp_path / f"log{number}", bad)
        out = tmp_path / f"report{number}.json"
        with pytest.raises(SystemExit) as exit_info:
            main(["evaluate", "--logs", str(log_dir), "--policy", str(bundle),
                  "--estimators", estimators, "--out", str(out)])
        assert exit_info.value.code == 1
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: ") and message in err and "\n" not in err, (message, err)
        assert not out.exists()


def _strict_json(path):
    def refuse(constant):
        raise AssertionError(f"invalid JSON constant {constant}")

    return json.loads(path.read_text(), parse_constant=refuse)


def test_the_report_is_valid_json_and_warns_when_few_decisions_carry_it(tmp_path, capsys):
    from flair_rec.cli.main import main
    from flair_rec.evaluation.targets import BundleTarget

    n = 300
    bundle, columns = _bundle_and_log(tmp_path, n=n, m=1)
    greedy = BundleTarget(bundle).candidates(columns["state"], 1).greedy  # (n, 1) positions
    other = (greedy + 1) % 200
    probabilities = {"slate_pscore": np.full(n, 0.5), "pscore_item_position": np.full((n, 1), 0.5),
                     "pscore_cascade": np.full((n, 1), 0.5)}
    # two decisions agree with the deterministic bundle: ESS 2, under 1% of 300
    slates = other.copy()
    slates[:2] = greedy[:2]
    log_dir = _write(tmp_path / "log", {**columns, **probabilities, "slate_ids": slates})
    out = tmp_path / "report.json"
    main(["evaluate", "--logs", str(log_dir), "--policy", str(bundle), "--estimators",
          "ips,snips,dr,iips,rips,cascade-dr", "--out", str(out)])
    printed = capsys.readouterr().out
    warnings = [line for line in printed.splitlines() if line.startswith("warning:")]
    assert len(warnings) == 1, printed
    assert "ips, snips, dr, iips, rips, cascade-dr rest on few decisions" in warnings[0]
    report = _strict_json(out)
    assert report["warnings"] == [warnings[0].removeprefix("warning: ")]
    for name, est in report["estimates"].items():
        assert est["ess"] == pytest.approx(2.0), name
        assert est["zero_weight_share"] == pytest.approx(298 / 300), name
        assert est["max_weight"] == pytest.approx(2.0), name
        # marked, and never an interval of zero width from 2 effective rows
        assert est["reliable"] is False and est["interval"] == "range bound", name
        assert est["ci_high"] - est["ci_low"] > 0.5, name
    table_rows = [line for line in printed.splitlines() if "unreliable" in line
                  and not line.startswith("warning:")]
    assert len(table_rows) == 6, printed
    # a log the bundle never agrees with: SNIPS is 0 / 0 -> null; the JSON stays valid
    log2 = _write(tmp_path / "log2", {**columns, **probabilities, "slate_ids": other})
    out2 = tmp_path / "report2.json"
    main(["evaluate", "--logs", str(log2), "--policy", str(bundle), "--estimators",
          "ips,snips", "--bootstrap", "10", "--out", str(out2)])
    report = _strict_json(out2)
    assert report["estimates"]["ips"]["value"] == 0.0
    snips = report["estimates"]["snips"]
    assert snips["value"] is None and snips["stderr"] is None and snips["ci_low"] is None


# ------------------------------------------------------------------ policies: run folders


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    from support.settings import TINY

    from flair_rec.config import resolve_config
    from flair_rec.training import train

    run = tmp_path_factory.mktemp("run") / "run"
    train(resolve_config("recsim", agent="flair", sets=TINY + ["eval_every=0",
                                                               "reference_episodes=0"],
                         steps=160, seed=0), run)
    return run


def test_cli_collect_and_evaluate_a_run_folder(tmp_path, tiny_run):
    from typer.testing import CliRunner

    from flair_rec.cli.main import app
    from flair_rec.evaluation.collect import CollectConfig, make_env, simulator_of_run
    from flair_rec.evaluation.targets import RunTarget

    runner = CliRunner()
    log_dir = tmp_path / "log"
    result = runner.invoke(app, ["collect", str(tiny_run), "--episodes", "40", "--epsilon",
                                 "0.5", "--m", "2", "--freeze-interests", "--seed", "1",
                                 "--out", str(log_dir)])
    assert result.exit_code == 0, result.output
    assert "wrote 800 decisions (40 episodes" in result.output
    out = tmp_path / "report.json"
    result = runner.invoke(app, ["evaluate", "--logs", str(log_dir), "--policy", str(tiny_run),
                                 "--estimators", "ips,snips,dr,iips,rips,cascade-dr",
                                 "--out", str(out)])
    assert result.exit_code == 0, result.output
    report = _strict_json(out)
    assert report["num_decisions"] == 800 and report["slate_size"] == 2
    assert report["policy"]["name"].startswith("run:")
    # the run's greedy slates on the logged states, valued by the simulator
    target = RunTarget(tiny_run)
    catalog, kwargs = simulator_of_run(target, None)
    sim = make_env(CollectConfig(catalog=catalog, env_kwargs=kwargs, m=2), 1)
    table = pa.Table.from_batches(list(iter_decision_batches(log_dir, ["state"])))
    states = np.stack(table.column("state").to_numpy(zero_copy_only=False)).astype(np.float32)
    truth = sim.expected_reward(states, target.candidates(states, 2).greedy).mean()
    for name in ("ips", "snips", "rips", "cascade-dr"):
        est = report["estimates"][name]
        assert abs(est["value"] - truth) < 3 * est["stderr"] + 1e-9, (name, est, truth)


def test_every_policy_kind_the_help_lists(tmp_path, tiny_run):
    """--help names two kinds of POLICY: a bundle folder and a run folder; both work, and
    anything else is refused with one line."""
    from typer.testing import CliRunner

    from flair_rec.cli.main import app, main
    from flair_rec.evaluation.collect import CollectConfig, collect
    from flair_rec.evaluation.targets import RunTarget

    runner = CliRunner()
    for command in ("evaluate", "collect"):
        output = runner.invoke(app, [command, "--help"], env={"COLUMNS": "200"}).output
        text = " ".join(output.replace("│", " ").split())
        assert "Model bundle or training run folder" in text, text
        assert "a model bundle folder" in text and "a training run folder" in text, text
    # a bundle exported from the run and the run itself give the same estimates
    from flair_rec.export import export_bundle

    bundle = export_bundle(tiny_run, tmp_path / "bundle")
    run = RunTarget(tiny_run)
    from flair_rec.evaluation.collect import simulator_of_run

    catalog, kwargs = simulator_of_run(run, None)
    collect(run, tmp_path / "log", CollectConfig(episodes=10, epsilon=0.5, m=1, seed=2,
                                                 catalog=catalog, env_kwargs=kwargs))
    reports = {}
    for kind, policy in (("bundle", bundle), ("run", tiny_run)):
        out = tmp_path / f"{kind}.json"
        result = runner.invoke(app, ["evaluate", "--logs", str(tmp_path / "log"), "--policy",
                                     str(policy), "--estimators", "ips,snips", "--out",
                                     str(out)])
        assert result.exit_code == 0, (kind, result.output)
        reports[kind] = _strict_json(out)
    for name in ("ips", "snips"):
        assert reports["bundle"]["estimates"][name]["value"] == pytest.approx(
            reports["run"]["estimates"][name]["value"], abs=0.02)
    neither = tmp_path / "neither"
    neither.mkdir()
    for argv in (["evaluate", "--logs", str(tmp_path / "log"), "--policy", str(neither)],
                 ["collect", str(neither), "--out", str(tmp_path / "x")]):
        with pytest.raises(SystemExit) as exit_info:
            main(argv)
        assert exit_info.value.code == 2
