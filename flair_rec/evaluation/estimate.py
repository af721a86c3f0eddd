"""The estimation pass of an evaluation (docs/evaluation.md): per batch the target policy's
probabilities of the logged slates and prefixes, the estimator suite and the ranking metrics."""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from flair_rec.evaluation.accumulators import EstimatorSuite
from flair_rec.evaluation.config import EvaluationConfig
from flair_rec.evaluation.estimators import (
    SELF_NORMALISED_REPLICATES,
    SLATE_ESTIMATORS,
    importance_weights,
    position_rewards,
)
from flair_rec.evaluation.log_columns import (
    RowProblem,
    by_slate_size,
    earlier_problem,
    list_matrix,
    nullable_floats,
    optional_clicks,
)
from flair_rec.evaluation.metrics import RankingMetrics
from flair_rec.evaluation.reward_model import CascadeRewardModel, RidgeRewardModel
from flair_rec.evaluation.scan import Needs
from flair_rec.evaluation.slices import Stream
from flair_rec.evaluation.targets import TargetPolicy
from flair_rec.logs import slot_offsets


@dataclass
class EstimateState:
    """The estimation pass of one shard; shards :meth:`merge` into the whole log's."""

    suite: EstimatorSuite
    metrics: RankingMetrics
    used: int = 0
    problem: tuple[int, str] | None = None
    timings: dict[str, float] = field(default_factory=dict)
    predictions: int = 0  # reward model predictions at logged slates checked against the clip
    clipped: int = 0  # ... and those outside it
    unclipped: int = 0  # decisions whose predictions are not clipped (expectation not exact)

    def merge(self, other: EstimateState) -> None:
        self.suite.merge(other.suite)
        self.metrics.merge(other.metrics)
        self.used += other.used
        self.predictions += other.predictions
        self.clipped += other.clipped
        self.unclipped += other.unclipped
        self.problem = earlier_problem(self.problem, other.problem)
        for key, value in other.timings.items():
            self.timings[key] = self.timings.get(key, 0.0) + value


@dataclass(frozen=True)
class EstimatePlan:
    """Everything an estimation shard needs besides its target (small and picklable)."""

    needs: Needs
    config: EvaluationConfig
    slate_size: int
    skip_missing: bool
    model: RidgeRewardModel | None = None
    cascade_model: CascadeRewardModel | None = None
    clip: tuple[float, float] | None = None
    """The range DM / DR predictions are clipped to (rewards in [0, 1]), or None."""
    self_normalised_replicates: int = SELF_NORMALISED_REPLICATES
    """Bootstrap replicates of SNIPS / SNDR when ``config.bootstrap`` is 0."""

    def columns(self) -> list[str]:
        return ["state", "slate_ids", "slate_keys", "reward", "clicks", "index_version",
                "position", *self.needs.propensity_columns()]


def estimate_shard(stream: Stream, target: TargetPolicy, plan: EstimatePlan) -> EstimateState:
    """The estimation pass over one stream of batches (see the module docstring)."""
    config, needs = plan.config, plan.needs
    state = EstimateState(
        suite=EstimatorSuite(needs.names, num_bootstrap=config.bootstrap, seed=config.seed + 1,
                             params=config.estimator_params,
                             self_normalised_replicates=plan.self_normalised_replicates),
        metrics=RankingMetrics(target.num_items, target.representations),
        timings=dict.fromkeys(("read", "inference", "probabilities", "reward_model",
                               "estimators", "metrics"), 0.0))
    table = plan.model.item_table(target.representations) if plan.model is not None else None
    timings = state.timings
    batches = stream(plan.columns())
    start = time.perf_counter()
    with contextlib.closing(batches):
        for first_row, batch in batches:
            try:
                start = _estimate_batch(state, first_row, batch, target, plan, table, start)
            except RowProblem as exc:
                state.problem = (exc.row, exc.template)
                break
    timings["read"] += time.perf_counter() - start
    return state


def _estimate_batch(state: EstimateState, first_row: int, batch: pa.RecordBatch,
                    target: TargetPolicy, plan: EstimatePlan, table, start: float) -> float:
    """One batch of the estimation pass; returns the time it ended (the next read starts).
    A batch mixing slate sizes is estimated one size at a time (each decision its own m)."""
    rows = first_row + np.arange(batch.num_rows, dtype=np.int64)
    if plan.skip_missing:
        ok = _pscore_ok(batch, plan.needs)
        if not ok.all():
            batch, rows = batch.filter(pa.array(ok)), rows[ok]
    if batch.num_rows == 0:
        return start
    lengths = pc.list_value_length(batch.column("slate_ids")).to_numpy(zero_copy_only=False)
    for m, index, part in by_slate_size(batch, lengths):
        start = _estimate_group(state, rows[index], part, m, target, plan, table, start)
    return start


def _clipped(state: EstimateState, values: np.ndarray, clip: tuple[float, float] | None
             ) -> np.ndarray:
    """Predictions clipped to the reward range (counted for the report)."""
    if clip is None:
        return values
    state.predictions += values.size
    state.clipped += int(np.count_nonzero((values < clip[0]) | (values > clip[1])))
    return np.clip(values, *clip)


def _clip_range(state: EstimateState, plan: EstimatePlan, target: TargetPolicy, cands,
                m: int, size: int) -> tuple[float, float] | None:
    """The clip range for these decisions, where the target's expectation of the clipped
    predictions is exact (DR stays unbiased only then): a deterministic target, or one given
    by probabilities over single items. Other decisions are counted as left unclipped."""
    if plan.clip is None:
        return None
    exact = (m == 1) if cands.distribution is not None else target.epsilon == 0.0
    if not exact:
        state.unclipped += size
        return None
    return plan.clip


def _target_reward_hat(plan: EstimatePlan, target: TargetPolicy, states: np.ndarray, cands,
                       slots: np.ndarray, table, clip) -> np.ndarray:
    """The reward model's expected decision reward under the target. (B,)

    A target given by probabilities averages every item's prediction over its distribution
    (each clipped first); a deterministic one predicts its slate; an epsilon-mixing one its
    expected representations (the model is linear in them)."""
    model, m = plan.model, slots.shape[1]
    if cands.distribution is not None:
        total = np.zeros(len(states))
        for j in range(m):
            items = model.predict_items(states, table, slots[:, j])  # (B, N)
            if clip is not None:
                items = np.clip(items, *clip)
            total += np.einsum("bn,bn->b", cands.distribution[:, j, :], items)
        return total
    if target.epsilon == 0.0:  # the target's slate is catalog items: E[c] = c
        value = model.predict_positions(states, cands.greedy, table, slots)
    else:
        value = model.predict_slate(states, target.expected_representations(cands, m), slots)
    return value if clip is None else np.clip(value, *clip)


def _logged_states(batch: pa.RecordBatch, rows: np.ndarray, target: TargetPolicy
                   ) -> np.ndarray:
    """The batch's states (B, S); RowProblem for another size than the policy's or a
    non-finite value."""
    states = list_matrix(batch, "state", np.float32, rows)
    if target.state_dim and states.shape[1] != target.state_dim:
        raise RowProblem(int(rows[0]), f"column 'state' has {states.shape[1]} values per "
                                       f"decision but the policy ({target.name}) expects "
                                       f"{target.state_dim} (from row {{row}})")
    bad_state = ~np.isfinite(states).all(axis=1)
    if bad_state.any():
        raise RowProblem(int(rows[np.argmax(bad_state)]),
                         "column 'state' row {row} has NaN or infinite values")
    return states


def _estimate_group(state: EstimateState, rows: np.ndarray, batch: pa.RecordBatch, m: int,
                    target: TargetPolicy, plan: EstimatePlan, table, start: float) -> float:
    """The decisions of one slate size ``m`` of a batch."""
    needs, timings = plan.needs, state.timings
    states = _logged_states(batch, rows, target)
    row0 = int(rows[0])
    slate_ids = list_matrix(batch, "slate_ids", np.int64, rows, m)
    slots = slot_offsets(batch.column("position"))[:, None] + np.arange(m)  # (B, m)
    reward = nullable_floats(batch, "reward")
    logging_pscore = nullable_floats(batch, "slate_pscore")
    clicks = optional_clicks(batch, m)
    logged, known = target.positions(slate_ids)
    if not known.all():
        unknown = slate_ids[~known]
        raise RowProblem(int(rows[np.argmax(~known.all(axis=1))]),
                         f"{unknown.size} logged slate items are not in the policy's catalog "
                         f"(first: item id {int(unknown[0])} in column 'slate_ids' at row "
                         "{row})")
    if target.item_keys is not None:
        _check_keys(batch, rows, logged, target)
    if needs.clicks and clicks is None:
        slate_names = ", ".join(n for n in needs.names if n in SLATE_ESTIMATORS)
        raise RowProblem(row0, f"{slate_names} need the per-position 'clicks' column, which is "
                               "null (from row {row})")
    now = time.perf_counter()
    timings["read"] += now - start

    # each decision against the catalog version it was served with (VersionedBundleTarget)
    cands = target.candidates_for_log(states, m, batch, rows=rows, slots=slots)
    after_inference = time.perf_counter()
    timings["inference"] += after_inference - now
    probabilities = target.probabilities(cands, logged, positions=needs.marginals)
    _check_known(needs, probabilities, rows, m)
    inputs: dict[str, np.ndarray | None] = {
        "reward": reward,
        "weight": importance_weights(probabilities.slate, logging_pscore),
    }
    if needs.marginals:
        inputs["position_weight"] = importance_weights(
            probabilities.position,
            list_matrix(batch, "pscore_item_position", np.float64, rows, m))
    if needs.cascade:
        inputs["cascade_weight"] = importance_weights(
            probabilities.prefix, list_matrix(batch, "pscore_cascade", np.float64, rows, m))
    if needs.clicks:
        inputs["position_reward"] = position_rewards(reward, clicks)
    after_probabilities = time.perf_counter()
    timings["probabilities"] += after_probabilities - after_inference
    clip = _clip_range(state, plan, target, cands, m, len(reward))
    if plan.model is not None:
        inputs["reward_hat_logged"] = _clipped(
            state, plan.model.predict_positions(states, logged, table, slots), clip)
        inputs["reward_hat_target"] = _target_reward_hat(plan, target, states, cands, slots,
                                                         table, clip)
    if plan.cascade_model is not None:
        logged_items = target.representations[logged]  # (B, m, D)
        inputs["position_reward_hat_logged"] = _clipped(state, plan.cascade_model.predict(
            states, logged_items, logged_items), clip)
        expected = plan.cascade_model.predict(
            states, logged_items, target.conditional_representations(cands, logged))
        inputs["position_reward_hat_target"] = (expected if clip is None
                                                else np.clip(expected, *clip))
    after_model = time.perf_counter()
    timings["reward_model"] += after_model - after_probabilities
    state.suite.update(rows=rows, **inputs)
    after_estimators = time.perf_counter()
    timings["estimators"] += after_estimators - after_model
    state.metrics.update(target_slate=cands.greedy, target_ranking=cands.candidate_pos,
                         logged_slate=logged, clicks=clicks)
    state.used += len(reward)
    end = time.perf_counter()
    timings["metrics"] += end - after_estimators
    return end


def _check_known(needs: Needs, probabilities, rows: np.ndarray, m: int) -> None:
    """A target given by position marginals alone does not know the probability of a whole
    slate (m > 1): the estimators that need it refuse, naming the first such decision."""
    for need, values, what in (("weight", probabilities.slate, "'slate_prob'"),
                               ("cascade_weight", probabilities.prefix, "'prefix_probs'")):
        names = needs.using(need)
        if names and np.isnan(values).any():
            row = int(rows[np.argmax(np.isnan(values).reshape(len(rows), -1).any(axis=1))])
            raise RowProblem(row, f"{', '.join(names)} need the target's probability of the "
                                  f"logged slate{'s prefixes' if need != 'weight' else ''} "
                                  f"(decision {{row}} has m = {m}): give the target "
                                  f"probabilities a {what} column, or use iips and dm")


def _check_keys(batch: pa.RecordBatch, rows: np.ndarray, logged: np.ndarray,
                target: TargetPolicy) -> None:
    """A string-id catalog's log: each ``slate_keys`` entry must be the policy's string id of
    the logged ``slate_ids`` entry (else log and policy come from different catalogs)."""
    if batch.schema.get_field_index("slate_keys") < 0:
        return
    column = batch.column("slate_keys")
    if column.null_count == len(column):
        return  # written without keys (an older log): the int64 ids are all there is
    present = ~np.asarray(column.is_null().to_numpy(zero_copy_only=False), dtype=bool)
    logged_keys = column.filter(pa.array(present))
    lengths = pc.list_value_length(logged_keys).to_numpy(zero_copy_only=False)
    width = logged.shape[1]
    if (lengths != width).any():
        row = int(rows[present][np.argmax(lengths != width)])
        raise RowProblem(row, f"column 'slate_keys' row {{row}} does not have the slate's "
                              f"{width} values")
    got = np.asarray(pc.list_flatten(logged_keys).to_pylist(), dtype=object).reshape(-1, width)
    want = target.item_keys.keys[logged[present]]  # (rows, m)
    wrong = got != want
    if wrong.any():
        r, j = np.argwhere(wrong)[0]
        raise RowProblem(int(rows[present][r]),
                         f"column 'slate_keys' row {{row}} holds {got[r, j]!r} for item id "
                         f"{int(target.item_ids[logged[present][r, j]])}, which is "
                         f"{want[r, j]!r} in the "
                         f"policy's catalog (log and policy come from different catalogs)")


def _pscore_ok(batch: pa.RecordBatch, needs: Needs) -> np.ndarray:
    """Rows whose propensities are present and > 0 (the scan refused impossible ones). (B,)"""
    pscore = pc.fill_null(batch.column("slate_pscore"), 0.0).to_numpy(zero_copy_only=False)
    ok = pscore > 0
    for name in needs.propensity_columns()[1:]:
        column = batch.column(name)
        present = column.is_valid().to_numpy(zero_copy_only=False)
        ok &= present
        if present.any():
            values = pc.fill_null(pc.list_flatten(column), 0.0).to_numpy(zero_copy_only=False)
            parents = pc.list_parent_indices(column).to_numpy(zero_copy_only=False)
            ok[np.unique(parents[~(values > 0)])] = False
    return ok
