"""Analytic tests of the off-policy estimators on synthetic bandits with a known true value."""

from __future__ import annotations

import numpy as np
import pytest

from flair_rec.errors import UsageError
from flair_rec.evaluation.accumulators import EstimatorSuite, evaluate_arrays
from flair_rec.evaluation.estimators import (
    parse_estimators,
    position_rewards,
)

NUM_CONTEXTS, NUM_ACTIONS = 40, 6


def _bandit(seed: int = 0):
    rng = np.random.default_rng(seed)
    click_prob = rng.uniform(0.05, 0.9, size=(NUM_CONTEXTS, NUM_ACTIONS))  # (C, A)
    logging_scores = rng.normal(size=(NUM_CONTEXTS, NUM_ACTIONS))
    logging = np.exp(logging_scores) / np.exp(logging_scores).sum(axis=1, keepdims=True)
    target_action = rng.integers(0, NUM_ACTIONS, size=NUM_CONTEXTS)  # deterministic target
    return click_prob, logging, target_action


def _log(click_prob, logging, n: int, rng: np.random.Generator):
    contexts = rng.integers(0, NUM_CONTEXTS, size=n)
    cumulative = logging[contexts].cumsum(axis=1)
    actions = (rng.random(n)[:, None] > cumulative).sum(axis=1)
    rewards = (rng.random(n) < click_prob[contexts, actions]).astype(np.float64)
    return contexts, actions, rewards


def _inputs(click_prob, logging, target_action, contexts, actions, rewards, model_noise):
    target_prob = (actions == target_action[contexts]).astype(np.float64)
    # A deliberately wrong reward model: DR must stay unbiased anyway.
    reward_hat = np.clip(click_prob + model_noise, 0, 1)
    return dict(
        reward=rewards,
        weight=target_prob / logging[contexts, actions],
        reward_hat_logged=reward_hat[contexts, actions],
        reward_hat_target=reward_hat[contexts, target_action[contexts]],
    )


def test_ips_dr_unbiased_snips_consistent_and_intervals_cover():
    click_prob, logging, target_action = _bandit()
    truth = click_prob[np.arange(NUM_CONTEXTS), target_action].mean()  # contexts are uniform
    model_noise = np.random.default_rng(1).normal(0.1, 0.2, size=click_prob.shape)  # biased
    rng = np.random.default_rng(2)
    names = ["ips", "snips", "dm", "dr"]
    values = {name: [] for name in names}
    covered = {name: 0 for name in names}
    num_logs = 300
    for _ in range(num_logs):
        log = _log(click_prob, logging, 400, rng)
        results = evaluate_arrays(names, **_inputs(click_prob, logging, target_action, *log,
                                                   model_noise))
        for name in names:
            values[name].append(results[name].value)
            covered[name] += results[name].ci_low <= truth <= results[name].ci_high
    for name in ("ips", "dr"):
        mean = np.mean(values[name])
        stderr = np.std(values[name], ddof=1) / np.sqrt(num_logs)
        assert abs(mean - truth) < 3 * stderr, (name, mean, truth, stderr)
        # The reported intervals are calibrated: ~95% of them cover the truth.
        assert 0.88 <= covered[name] / num_logs <= 0.99, (name, covered[name])
    # DR beats IPS in variance with a (noisy) reward model.
    assert np.std(values["dr"]) < np.std(values["ips"])
    # DM with a wrong model is biased: the test would catch an estimator that ignores weights.
    dm_mean = np.mean(values["dm"])
    dm_stderr = np.std(values["dm"], ddof=1) / np.sqrt(num_logs)
    assert abs(dm_mean - truth) > 3 * dm_stderr
    # SNIPS: consistent on one large log, within 3 of its own standard errors.
    big = _log(click_prob, logging, 200_000, rng)
    result = evaluate_arrays(["snips"], **_inputs(click_prob, logging, target_action, *big,
                                                  model_noise))["snips"]
    assert abs(result.value - truth) < 3 * result.stderr
    assert result.stderr < 0.01


def test_logged_value_and_ess():
    rewards = np.array([1.0, 0.0, 1.0, 1.0])
    weight = np.array([2.0, 2.0, 2.0, 2.0])
    results = evaluate_arrays(["ips", "snips"], reward=rewards, weight=weight)
    assert results["logged"].value == pytest.approx(0.75)
    assert results["ips"].value == pytest.approx(1.5)
    assert results["snips"].value == pytest.approx(0.75)
    assert results["ips"].ess == pytest.approx(4.0)  # equal weights: ESS = n
    uneven = evaluate_arrays(["ips"], reward=rewards, weight=np.array([4.0, 0.0, 0.0, 0.0]))
    assert uneven["ips"].ess == pytest.approx(1.0)


def test_batches_give_the_same_estimate_as_one_pass():
    click_prob, logging, target_action = _bandit()
    model_noise = np.zeros_like(click_prob)
    log = _log(click_prob, logging, 5_000, np.random.default_rng(3))
    inputs = _inputs(click_prob, logging, target_action, *log, model_noise)
    names = ["ips", "snips", "dm", "dr"]
    whole = evaluate_arrays(names, num_bootstrap=50, seed=7, **inputs)
    suite = EstimatorSuite(names, num_bootstrap=50, seed=7)
    bounds = [0, 1, 17, 900, 901, 3000, 5000]
    for start, stop in zip(bounds[:-1], bounds[1:], strict=True):
        suite.update(**{key: value[start:stop] for key, value in inputs.items()})
    split = suite.results()
    for name in [*names, "logged"]:
        for field in ("value", "stderr", "ci_low", "ci_high", "ess"):
            assert getattr(split[name], field) == pytest.approx(getattr(whole[name], field),
                                                                rel=1e-9), (name, field)
    # The bootstrap interval is close to the normal one on a large-ish log.
    assert whole["ips"].ci_high - whole["ips"].ci_low == pytest.approx(
        2 * 1.96 * whole["ips"].stderr, rel=0.35)


def _slate_bandit(seed: int):
    """Two positions, each filled independently from its own 4 items."""
    rng = np.random.default_rng(seed)
    contexts, m, items = 10, 2, 4
    logging = rng.dirichlet(np.ones(items) * 2, size=(contexts, m))  # (C, m, A)
    target = rng.integers(0, items, size=(contexts, m))               # deterministic
    base = rng.uniform(0.1, 0.6, size=(contexts, m, items))
    return logging, target, base


def _slate_log(logging, base, n, rng, cascade: bool):
    contexts = rng.integers(0, logging.shape[0], size=n)
    m = logging.shape[1]
    actions = np.empty((n, m), dtype=np.int64)
    for j in range(m):
        cumulative = logging[contexts, j].cumsum(axis=1)
        actions[:, j] = (rng.random(n)[:, None] > cumulative).sum(axis=1)
    prob = base[contexts[:, None], np.arange(m), actions]  # (n, m)
    if cascade:
        # The click at position 1 depends on the item above it: position 0's item 0 helps.
        prob[:, 1] = np.where(actions[:, 0] == 0, prob[:, 1] * 1.5, prob[:, 1] * 0.5)
    clicks = (rng.random((n, m)) < prob).astype(np.int8)
    return contexts, actions, clicks


def _slate_truth(base, target, cascade: bool):
    contexts, m = target.shape
    prob = base[np.arange(contexts)[:, None], np.arange(m), target]
    if cascade:
        prob[:, 1] = np.where(target[:, 0] == 0, prob[:, 1] * 1.5, prob[:, 1] * 0.5)
    return prob.sum(axis=1).mean()


@pytest.mark.parametrize("cascade", [False, True])
def test_slate_estimators_unbiased_under_their_assumptions(cascade: bool):
    logging, target, base = _slate_bandit(4)
    truth = _slate_truth(base, target, cascade)
    rng = np.random.default_rng(5)
    names = ["ips", "iips", "rips"]
    values = {name: [] for name in names}
    num_logs = 200
    for _ in range(num_logs):
        contexts, actions, clicks = _slate_log(logging, base, 300, rng, cascade)
        m = actions.shape[1]
        logging_position = logging[contexts[:, None], np.arange(m), actions]  # (n, m)
        target_position = (actions == target[contexts]).astype(np.float64)
        reward = clicks.sum(axis=1).astype(np.float64)
        results = evaluate_arrays(
            names, reward=reward,
            weight=target_position.prod(axis=1) / logging_position.prod(axis=1),
            position_weight=target_position / logging_position,
            # independent positions: the prefix probability is the product of marginals
            cascade_weight=(target_position.cumprod(axis=1)
                            / logging_position.cumprod(axis=1)),
            position_reward=position_rewards(reward, clicks),
        )
        for name in names:
            values[name].append(results[name].value)
    unbiased = ["ips", "rips"] if cascade else names
    for name in unbiased:
        mean = np.mean(values[name])
        stderr = np.std(values[name], ddof=1) / np.sqrt(num_logs)
        assert abs(mean - truth) < 3 * stderr, (name, mean, truth, stderr)
    if cascade:
        # IIPS ignores the interaction and is measurably biased here.
        mean = np.mean(values["iips"])
        stderr = np.std(values["iips"], ddof=1) / np.sqrt(num_logs)
        assert abs(mean - truth) > 3 * stderr
    # The position-wise estimators have lower variance than whole-slate IPS.
    assert np.std(values["iips"]) < np.std(values["ips"])


def test_position_rewards_credit_clicked_positions():
    clicks = np.array([[1, 0, 1], [0, 0, 0], [0, 1, 0]], dtype=np.int8)
    reward = np.array([4.0, 1.0, 2.0])
    np.testing.assert_allclose(position_rewards(reward, clicks),
                               [[2.0, 0.0, 2.0], [0.0, 0.0, 0.0], [0.0, 2.0, 0.0]])


def test_parse_estimators():
    assert parse_estimators("dr, IPS,sips") == ["ips", "dr"]
    with pytest.raises(UsageError, match="unknown estimator 'foo'"):
        parse_estimators("ips,foo")
    with pytest.raises(UsageError, match="no estimator"):
        parse_estimators(" , ")


@pytest.mark.parametrize("state_dim,item_dim,m,max_bilinear", [
    (6, 5, 1, 1024), (5, 4, 3, 1024), (40, 30, 2, 256)])
def test_reward_model_catalog_fast_path_equals_features(state_dim, item_dim, m, max_bilinear):
    """predict_positions (per-item table) == predict_slate on gathered items, projections too."""
    from flair_rec.evaluation.reward_model import RidgeRewardModel

    rng = np.random.default_rng(state_dim)
    reps = rng.normal(size=(300, item_dim)).astype(np.float32)
    states = rng.normal(size=(2000, state_dim)).astype(np.float32)
    positions = rng.integers(0, 300, size=(2000, m))
    targets = rng.random((2000, m))
    model = RidgeRewardModel(state_dim=state_dim, item_dim=item_dim, slate_size=m,
                             max_bilinear=max_bilinear).fit(states, reps[positions], targets)
    assert (model.state_proj is not None) == (max_bilinear < state_dim * item_dim)
    fast = model.predict_positions(states, positions, model.item_table(reps))
    np.testing.assert_allclose(fast, model.predict_slate(states, reps[positions]), atol=1e-9)


def test_few_effective_rows_never_give_a_zero_width_interval():
    """The issue's case: five decisions carry all the weight and all were clicked. SNIPS is
    1.0 and its residuals are all 0, so the delta method and any resampling of those rows
    say stderr 0; the estimate is marked unreliable and its interval is Agresti-Coull's
    for 5 observations instead."""
    n = 500
    reward = np.zeros(n)
    weight = np.zeros(n)
    reward[:5], weight[:5] = 1.0, 100.0  # ESS 5
    reward[5:60] = 1.0  # clicks elsewhere: the reward range is [0, 1]
    results = evaluate_arrays(["ips", "snips"], reward=reward, weight=weight)
    snips = results["snips"]
    assert snips.value == pytest.approx(1.0) and snips.ess == pytest.approx(5.0)
    assert not snips.reliable and snips.interval == "range bound"
    assert snips.stderr > 0.1 and snips.ci_low < 0.75 and snips.ci_high > 1.0
    assert not results["ips"].reliable and results["ips"].ci_high > results["ips"].ci_low
    # zero clicks among 62 effective rows: the interval is not [0, 0] either
    weight = np.zeros(n)
    weight[100:162] = 80.0  # rows with reward 0
    ips = evaluate_arrays(["ips"], reward=reward, weight=weight)["ips"]
    assert ips.value == 0.0 and ips.reliable and ips.interval == "range bound"
    assert ips.ci_high == pytest.approx(0.0406, abs=1e-3)
    # many effective rows: the ordinary intervals, SNIPS's from the bootstrap
    rng = np.random.default_rng(0)
    big = evaluate_arrays(["ips", "snips"], reward=rng.random(5_000),
                          weight=rng.exponential(size=5_000))
    assert big["ips"].reliable and big["ips"].interval == "normal"
    assert big["snips"].reliable and big["snips"].interval == "bootstrap"


def test_sndr_switch_dr_and_dros_against_their_definitions():
    rng = np.random.default_rng(7)
    n = 2_000
    reward = (rng.random(n) < 0.3).astype(float)
    weight = rng.exponential(size=n) * (rng.random(n) < 0.5)
    q_logged, q_target = rng.random(n), rng.random(n)
    inputs = dict(reward=reward, weight=weight, reward_hat_logged=q_logged,
                  reward_hat_target=q_target)
    lam = 1.5
    results = evaluate_arrays(["dr", "sndr", "switch-dr", "dros"], params={
        "switch-dr": {"lambda": lam}, "dros": {"lambda": lam}}, **inputs)
    residual = reward - q_logged
    expected = {
        "dr": np.mean(q_target + weight * residual),
        "sndr": np.mean(q_target) + np.mean(weight * residual) / np.mean(weight),
        "switch-dr": np.mean(q_target + (weight <= lam) * weight * residual),
        "dros": np.mean(q_target + lam * weight / (weight**2 + lam) * residual)}
    for name, value in expected.items():
        assert results[name].value == pytest.approx(value, rel=1e-12), name
    # lambda = inf is DR for both; Switch-DR's lambda = 0 and DRos's lambda = 0 are DM
    extremes = evaluate_arrays(["switch-dr", "dros"], **inputs)
    for name in ("switch-dr", "dros"):
        assert extremes[name].value == pytest.approx(expected["dr"], rel=1e-12)
    zero = evaluate_arrays(["dm", "dros"], params={"dros": {"lambda": 0.0}}, **inputs)
    assert zero["dros"].value == pytest.approx(zero["dm"].value, rel=1e-12)
    # the tuning parameters as --estimator-param gives them
    from flair_rec.evaluation.estimators import parse_estimator_params

    assert parse_estimator_params(["switch-dr.lambda=10", "DROS.lambda=inf"]) == {
        "switch-dr": {"lambda": 10.0}, "dros": {"lambda": float("inf")}}
    with pytest.raises(UsageError, match="expected NAME.PARAM=VALUE"):
        parse_estimator_params(["ips.lambda=3"])
