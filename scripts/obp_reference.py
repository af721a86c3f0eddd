"""Open Bandit Pipeline's side of docs/results/open-bandit.md (runs with obp 0.5.7, Python 3.9).

flair-rec never imports obp; this script is the one place that does, in its own environment::

    PYENV_VERSION=3.9.18 python3.9 -m venv /work/obp39
    /work/obp39/bin/pip install obp==0.5.7 "matplotlib<3.9" "seaborn<0.13"

    # 1. the data: OBP's own bandit_feedback of the Open Bandit Dataset sample that ships
    #    inside the obp package (ZOZOTOWN, "all" campaign, 10 000 rounds per logging policy),
    #    and the Bernoulli TS policy's action_dist (OBP's ZOZOTOWN prior, 100 000 draws)
    /work/obp39/bin/python scripts/obp_reference.py data --out tests/fixtures/open_bandit

    # 2. OBP's estimates of BTS from the random log, fed flair-rec's reward-model predictions
    #    (written by scripts/open_bandit.py --predictions)
    /work/obp39/bin/python scripts/obp_reference.py estimate \\
        --data tests/fixtures/open_bandit --predictions /tmp/obd-predictions.npz \\
        --out tests/fixtures/open_bandit/obp_reference.json

The files of step 1 and the JSON of step 2 are committed (tests/fixtures/open_bandit/); the
suite's tests/test_open_bandit.py checks flair-rec's estimates against that JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

BTS_SEED = 12345  # OBP's examples' random_state
BTS_DRAWS = 100_000  # OBP's default n_sim
SWITCH_LAMBDA = 10.0  # Switch-DR keeps the correction where w <= 10
DROS_LAMBDA = 100.0  # DRos shrinks weights as 100 w / (w^2 + 100)


def data(out: Path) -> None:
    import obp
    from obp.dataset import OpenBanditDataset
    from obp.policy import BernoulliTS

    out.mkdir(parents=True, exist_ok=True)
    summary = {"obp": obp.__version__, "campaign": "all"}
    for policy in ("random", "bts"):
        dataset = OpenBanditDataset(behavior_policy=policy, campaign="all")
        feedback = dataset.obtain_batch_bandit_feedback()
        summary[f"{policy}_rounds"] = int(feedback["n_rounds"])
        summary[f"{policy}_mean_reward"] = float(np.mean(feedback["reward"]))
        if policy == "random":  # the log the estimators read (the BTS log: its own mean only)
            np.savez_compressed(out / "random_all.npz", **feedback)
    bts = BernoulliTS(n_actions=80, len_list=3, is_zozotown_prior=True, campaign="all",
                      random_state=BTS_SEED)
    dist = bts.compute_batch_action_dist(n_sim=BTS_DRAWS, n_rounds=1)[0]  # (80, 3)
    np.save(out / "bts_action_dist.npy", dist)
    summary.update(bts_seed=BTS_SEED, bts_draws=BTS_DRAWS)
    (out / "obd.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(json.dumps(summary))


def estimate(data_dir: Path, predictions: Path, out: Path) -> None:
    import obp
    from obp.ope import (
        DirectMethod,
        DoublyRobust,
        DoublyRobustWithShrinkage,
        InverseProbabilityWeighting,
        OffPolicyEvaluation,
        SelfNormalizedDoublyRobust,
        SelfNormalizedInverseProbabilityWeighting,
        SwitchDoublyRobust,
    )

    feedback = {key: value.item() if value.ndim == 0 else value
                for key, value in np.load(data_dir / "random_all.npz").items()}
    n = feedback["n_rounds"]
    action_dist = np.tile(np.load(data_dir / "bts_action_dist.npy")[None], (n, 1, 1))
    q_hat = np.load(predictions)["estimated_rewards_by_reg_model"]  # (n, 80, 3)
    names = {"ips": InverseProbabilityWeighting(), "snips":
             SelfNormalizedInverseProbabilityWeighting(), "dm": DirectMethod(),
             "dr": DoublyRobust(), "sndr": SelfNormalizedDoublyRobust(),
             "switch-dr": SwitchDoublyRobust(lambda_=SWITCH_LAMBDA),
             "dros": DoublyRobustWithShrinkage(lambda_=DROS_LAMBDA)}
    ope = OffPolicyEvaluation(bandit_feedback=feedback, ope_estimators=list(names.values()))
    values = ope.estimate_policy_values(action_dist=action_dist,
                                        estimated_rewards_by_reg_model=q_hat)
    by_ours = {ours: float(values[estimator.estimator_name])
               for ours, estimator in names.items()}
    result = {"obp": obp.__version__, "target": "bts (action_dist, ZOZOTOWN prior)",
              "log": "random, campaign all", "estimator_params": {
                  "switch-dr": {"lambda": SWITCH_LAMBDA}, "dros": {"lambda": DROS_LAMBDA}},
              "predictions_sum": float(q_hat.sum()), "estimates": by_ours}
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    one = sub.add_parser("data", help="OBP's bandit_feedback and BTS action_dist")
    one.add_argument("--out", type=Path, required=True)
    two = sub.add_parser("estimate", help="OBP's estimates with given predictions")
    two.add_argument("--data", type=Path, required=True)
    two.add_argument("--predictions", type=Path, required=True)
    two.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    if args.command == "data":
        data(args.out)
    else:
        estimate(args.data, args.predictions, args.out)


if __name__ == "__main__":
    sys.exit(main())
