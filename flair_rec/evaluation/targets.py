"""Target policies for off-policy evaluation: a model bundle, a run's checkpoint, or a rule.

A target policy only has to say, for a batch of states, which candidates it retrieves
and how it scores them (:meth:`TargetPolicy.candidates`). Everything else -- its greedy
slate, the probability of any logged slate under its epsilon-mixing version, the
per-position marginals and the expected item representation at each position (for the
direct method) -- follows exactly from :mod:`flair_rec.propensity`, in catalog
*positions* (row ``p`` of ``representations`` is item ``item_ids[p]``).

* :class:`BundleTarget` runs a bundle through :class:`flair_rec.serving.Recommender`
  (numpy + onnxruntime + faiss, no torch).
* :class:`RunTarget` runs a training run's checkpoint (``flair_rec.training.load_run``;
  imports torch, so only when asked for).
* :class:`ScoringTarget` scores every catalog item with a fixed rule ``score(states, reps)``
  (tests, the best-item reference, heuristics).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from flair_rec.errors import CheckpointError, UsageError
from flair_rec.id_map import IdMap
from flair_rec.propensity import (
    POOLS,
    conditional_expectations,
    greedy_slates,
    position_marginals,
    prefix_probabilities,
)


@dataclass
class TargetCandidates:
    """What the target policy retrieves for a batch of B states."""

    candidate_pos: np.ndarray  # (B, K) int64 catalog positions, -1 padded
    candidate_scores: np.ndarray  # (B, K) float64 scores, -inf where padded
    greedy: np.ndarray  # (B, m) int64 positions: the epsilon = 0 slate
    # a target given by probabilities (flair_rec.evaluation.stochastic): its distribution
    distribution: np.ndarray | None = None  # (B, m, N) P(item at each slate position)
    slate_probs: np.ndarray | None = None  # (B,) P(the logged slate), when given
    prefix_probs: np.ndarray | None = None  # (B, m) P(the logged slate[:j+1]), when given


@dataclass
class TargetProbabilities:
    """The target's probabilities of a batch of B logged slates (m positions)."""

    slate: np.ndarray  # (B,) float64 P(whole slate)
    position: np.ndarray | None  # (B, m) float64 P(item j at position j), None if not asked
    prefix: np.ndarray  # (B, m) float64 P(slate[:j+1]); prefix[:, -1] == slate


class TargetPolicy:
    """Base class: subclasses set the catalog and implement :meth:`candidates`.

    :meth:`factory` returns a picklable zero-argument callable that builds the same target
    again, so that other processes (Ray workers) can evaluate shards of a log with it.
    """

    name: str = "target"
    item_ids: np.ndarray  # (N,) int64
    representations: np.ndarray  # (N, D) float32, what the reward model sees
    state_dim: int
    epsilon: float = 0.0
    pool: str = "catalog"
    item_keys = None  # flair_rec.item_keys.KeyMap of a string-id catalog, else None
    catalog_options: dict = {}  # noqa: RUF012 - how the policy's catalog file is read (id_col, ...)

    @property
    def num_items(self) -> int:
        return int(self.item_ids.shape[0])

    def candidates(self, states: np.ndarray, m: int) -> TargetCandidates:
        raise NotImplementedError

    def candidates_for_log(self, states: np.ndarray, m: int, batch: Any, *,
                           rows: np.ndarray | None = None,
                           slots: np.ndarray | None = None) -> TargetCandidates:
        """:meth:`candidates` for the logged decisions of ``batch`` (a decision log record
        batch, one row per state; ``rows`` their row numbers in the log, ``slots`` (B, m) the
        page slot of each position); a target of one catalog version needs only the states."""
        return self.candidates(states, m)

    # ------------------------------------------------------------ id mapping
    @property
    def id_map(self) -> IdMap:
        """The map of ``item_ids`` (made on first use, again if ``item_ids`` is replaced)."""
        made = self.__dict__.get("_id_map")
        if made is None or made[0] is not self.item_ids:
            made = self._id_map = (self.item_ids, IdMap(self.item_ids))
        return made[1]

    def positions(self, item_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Item ids (any shape) -> (positions, known) with -1 where the id is not in the catalog."""
        return self.id_map.find(item_ids)

    # ----------------------------------------------------------- probabilities
    def probabilities(self, cands: TargetCandidates, logged: np.ndarray, *,
                      positions: bool = True) -> TargetProbabilities:
        """The target's probabilities of the logged slates ``logged`` (B, m positions).

        Deterministic target: indicators of matching the greedy slate (prefix: matching its
        first j + 1 items); epsilon > 0: the exact epsilon-mixing probabilities
        (:mod:`flair_rec.propensity`). ``positions=False`` skips the per-position marginals.
        """
        if self.epsilon == 0.0:
            match = logged == cands.greedy  # (B, m)
            prefix = np.cumprod(match, axis=1).astype(np.float64)
            return TargetProbabilities(prefix[:, -1].copy(),
                                       match.astype(np.float64) if positions else None, prefix)
        kwargs = dict(epsilon=self.epsilon, pool=self.pool, num_items=self.num_items)
        prefix = prefix_probabilities(logged, cands.candidate_pos, cands.candidate_scores,
                                      **kwargs)
        marginal = (position_marginals(logged, cands.candidate_pos, cands.candidate_scores,
                                       **kwargs) if positions else None)
        return TargetProbabilities(prefix[:, -1].copy(), marginal, prefix)

    def conditional_representations(self, cands: TargetCandidates,
                                    logged: np.ndarray) -> np.ndarray:
        """E[c_{a_j} | the logged prefix logged[:, :j]] under the target: (B, m, D) float64.

        What Cascade-DR's per-position reward model is averaged over (it is linear in c).
        A deterministic target's item at j is its greedy choice given the logged prefix.
        """
        return conditional_expectations(self.representations, logged, cands.candidate_pos,
                                        cands.candidate_scores, epsilon=self.epsilon,
                                        pool=self.pool, num_items=self.num_items)

    def factory(self) -> Callable[[], TargetPolicy]:
        """A picklable callable that rebuilds this target (in another process)."""
        raise NotImplementedError(f"{type(self).__name__} cannot be rebuilt elsewhere")

    def item_distribution(self, cands: TargetCandidates, m: int) -> np.ndarray:
        """P(item p at position j) under the target: (B, m, N) float64 (OBP's action_dist,
        position-major). Deterministic: the greedy slate's indicators; epsilon > 0: every
        candidate's exact marginal, the rest of the mass spread evenly over the pool."""
        batch = len(cands.greedy)
        out = np.zeros((batch, m, self.num_items))
        if self.epsilon == 0.0:
            np.put_along_axis(out, cands.greedy[:, :m, None], 1.0, axis=2)
            return out
        kwargs = dict(epsilon=self.epsilon, pool=self.pool, num_items=self.num_items)
        valid = cands.candidate_pos >= 0
        mass = np.zeros((batch, m))
        rows = np.arange(batch)
        for column in range(cands.candidate_pos.shape[1]):
            slate = np.repeat(cands.candidate_pos[:, column:column + 1], m, axis=1)
            marginal = position_marginals(slate, cands.candidate_pos, cands.candidate_scores,
                                          **kwargs) * valid[:, column:column + 1]  # (B, m)
            item = np.where(valid[:, column], cands.candidate_pos[:, column], 0)
            first = ~np.any(cands.candidate_pos[:, :column] == item[:, None], axis=1)
            add = marginal * (valid[:, column] & first)[:, None]  # each item once
            out[rows, :, item] += add
            mass += add
        if self.pool == "catalog":
            others = np.ones((batch, self.num_items), dtype=bool)
            others[rows[:, None], np.where(valid, cands.candidate_pos, 0)] &= ~valid
            share = np.clip(1.0 - mass, 0.0, 1.0) / np.maximum(others.sum(axis=1), 1)[:, None]
            out += others[:, None, :] * share[:, :, None]
        return out

    def expected_representations(self, cands: TargetCandidates, m: int) -> np.ndarray:
        """E[c_{a_j}] under the target at each position j: (B, m, D) float64.

        Exact for epsilon-mixing: every candidate's marginal at j from
        :func:`position_marginals`, and (catalog pool) all non-candidates share one marginal.
        """
        reps = self.representations
        if self.epsilon == 0.0:
            return reps[cands.greedy].astype(np.float64)
        batch, width = cands.candidate_pos.shape
        kwargs = dict(epsilon=self.epsilon, pool=self.pool, num_items=self.num_items)
        valid = cands.candidate_pos >= 0
        cand_reps = reps[np.where(valid, cands.candidate_pos, 0)].astype(np.float64)  # (B,K,D)
        cand_reps[~valid] = 0.0
        expected = np.zeros((batch, m, reps.shape[1]))
        mass = np.zeros((batch, m))
        for column in range(width):
            slate = np.repeat(cands.candidate_pos[:, column:column + 1], m, axis=1)
            marginal = position_marginals(slate, cands.candidate_pos, cands.candidate_scores,
                                          **kwargs) * valid[:, column:column + 1]  # (B, m)
            expected += marginal[:, :, None] * cand_reps[:, column, None, :]
            mass += marginal
        if self.pool == "catalog":
            # The remaining probability is spread evenly over the non-candidate items.
            others = self.num_items - valid.sum(axis=1)  # (B,)
            rest_sum = reps.sum(axis=0, dtype=np.float64)[None, :] - cand_reps.sum(axis=1)
            rest_mean = rest_sum / np.maximum(others, 1)[:, None]  # (B, D)
            expected += np.clip(1.0 - mass, 0.0, 1.0)[:, :, None] * rest_mean[:, None, :]
        return expected


class LogBoundTarget(TargetPolicy):
    """Base class of a target that answers only for the decisions of a log: it needs more of
    each logged decision than its state, so it implements :meth:`candidates_for_log` and
    refuses bare states with the error ``without_log`` (which says what it needs)."""

    without_log = "this target needs more of each decision than its state"

    def candidates(self, states: np.ndarray, m: int) -> TargetCandidates:
        raise UsageError(f"{self.without_log} (evaluate a decision log)")


def _check_target_settings(epsilon: float, pool: str) -> None:
    if not 0.0 <= float(epsilon) <= 1.0:
        raise UsageError(f"--target-epsilon must be in [0, 1], got {epsilon}")
    if pool not in POOLS:
        raise UsageError(f"--target-pool must be one of {', '.join(POOLS)}, got {pool!r}")


CHUNK_ROWS = 16_384  # rows per Recommender call when a batch is larger


class BundleTarget(TargetPolicy):
    """A model bundle served by :class:`flair_rec.serving.Recommender` (no torch)."""

    def __init__(self, bundle_dir: str | Path, *, epsilon: float = 0.0, pool: str = "catalog",
                 intra_op_threads: int = 1, faiss_threads: int = 1,
                 chunk_rows: int = CHUNK_ROWS):
        from flair_rec.serving import Recommender

        _check_target_settings(epsilon, pool)
        if chunk_rows < 1:
            raise UsageError(f"chunk_rows must be >= 1, got {chunk_rows}")
        self.chunk_rows = int(chunk_rows)
        self._rebuild = functools.partial(
            BundleTarget, str(bundle_dir), epsilon=float(epsilon), pool=pool,
            intra_op_threads=intra_op_threads, faiss_threads=faiss_threads,
            chunk_rows=int(chunk_rows))
        self.recommender = Recommender(bundle_dir, intra_op_threads=intra_op_threads,
                                       faiss_threads=faiss_threads)
        self.name = f"bundle:{Path(bundle_dir)}"
        self.item_ids = np.asarray(self.recommender.item_ids, dtype=np.int64)
        self.representations = self.recommender.representations
        self.state_dim = int(self.recommender.state_dim)
        self.k = int(self.recommender.k)
        self.epsilon, self.pool = float(epsilon), pool
        self.manifest = self.recommender.manifest.to_dict()
        self.item_keys = self.recommender.item_keys
        self.catalog_options = dict(self.recommender.manifest.catalog_options)

    def factory(self) -> Callable[[], TargetPolicy]:
        return self._rebuild

    def candidates(self, states: np.ndarray, m: int) -> TargetCandidates:
        if len(states) > self.chunk_rows:
            # Cache-sized pieces: the (rows, K, D) candidate representations the selection
            # graph reads stay in cache instead of streaming ~80 MB per 65 536 rows.
            parts = [self.candidates(states[start:start + self.chunk_rows], m)
                     for start in range(0, len(states), self.chunk_rows)]
            return TargetCandidates(*(np.concatenate([getattr(p, name) for p in parts])
                                      for name in ("candidate_pos", "candidate_scores",
                                                   "greedy")))
        rec = self.recommender.recommend(states, m)
        return TargetCandidates(
            candidate_pos=rec.candidate_positions.astype(np.int64),
            candidate_scores=rec.candidate_scores.astype(np.float64),
            greedy=rec.item_positions.astype(np.int64),
        )


class RunTarget(TargetPolicy):
    """A training run's checkpoint (``flair_rec.training.load_run``; imports torch)."""

    def __init__(self, run_dir: str | Path, *, epsilon: float = 0.0, pool: str = "catalog"):
        _check_target_settings(epsilon, pool)
        try:
            from flair_rec.training import load_run  # a run target needs torch; a bundle does not
        except ImportError as exc:  # pragma: no cover - training ships with the package
            raise CheckpointError(f"{run_dir}: cannot load runs ({exc})") from exc
        run = load_run(run_dir)
        spec = run.spec
        if not getattr(spec, "discrete", True) or run.representations is None:
            raise CheckpointError(f"{run_dir}: only discrete (catalog) runs can be evaluated "
                                  "(this run has no item representations)")
        self.agent, self.config = run.agent, run.config
        self.name = f"run:{Path(run_dir)}"
        self.representations = np.asarray(run.representations, dtype=np.float32)
        if run.item_ids is not None and len(run.item_ids) == len(self.representations):
            self.item_ids = np.asarray(run.item_ids, dtype=np.int64)
        else:
            self.item_ids = np.arange(len(self.representations), dtype=np.int64)
        self.state_dim = int(getattr(spec, "state_dim", 0) or 0)
        self.epsilon, self.pool = float(epsilon), pool
        self._rebuild = functools.partial(RunTarget, str(run_dir), epsilon=float(epsilon),
                                          pool=pool)
        self.manifest = {"run": str(run_dir), "run_id": run.run_id,
                         "policy_version": f"{run.run_id}@{run.global_step}",
                         "index_version": str(run.catalog_info.get("sha256", ""))}
        if run.item_keys is not None:
            from flair_rec.item_keys import KeyMap

            self.item_keys = KeyMap(run.item_keys)
        self.catalog_options = {key: run.catalog_info[key] for key in ("id_col",
                                                                       "embedding_cols")
                                if run.catalog_info.get(key)}

    def factory(self) -> Callable[[], TargetPolicy]:
        return self._rebuild

    def candidates(self, states: np.ndarray, m: int) -> TargetCandidates:
        if not states.flags.writeable:  # arrow-backed: torch wants writable memory
            states = states.copy()
        decision = self.agent.act(states, explore=False)
        if decision.candidate_ids is None:
            raise CheckpointError(f"{self.name}: the agent retrieves no discrete candidates")
        cand_pos = np.asarray(decision.candidate_ids, dtype=np.int64)
        scores = np.asarray(decision.candidate_scores, dtype=np.float64)
        greedy = np.asarray(decision.actions, dtype=np.int64).reshape(len(states), -1)
        if greedy.shape[1] != m:
            # The agent's own slate size differs from the log's: its epsilon = 0 slate of m
            # items (the top m distinct candidates; several queries may retrieve one item).
            greedy = greedy_slates(cand_pos, scores, m=m, pool=self.pool,
                                   num_items=self.num_items)
        return TargetCandidates(cand_pos, scores, greedy)


class ScoringTarget(TargetPolicy):
    """Scores every catalog item with ``score_fn(states (B,S), reps (N,D)) -> (B, N)``.

    Its candidates are the top ``k`` items by score. Used by tests (policies defined by
    fixed scoring rules) and for reference policies such as RecSim's best item.
    """

    def __init__(self, score_fn, *, representations: np.ndarray, item_ids: np.ndarray | None = None,
                 state_dim: int, k: int = 10, epsilon: float = 0.0, pool: str = "catalog",
                 name: str = "scoring"):
        _check_target_settings(epsilon, pool)
        self.score_fn = score_fn
        self.representations = np.asarray(representations, dtype=np.float32)
        n = len(self.representations)
        self.item_ids = np.arange(n, dtype=np.int64) if item_ids is None else np.asarray(item_ids)
        self.state_dim, self.k = int(state_dim), int(k)
        self.epsilon, self.pool, self.name = float(epsilon), pool, name
        self.manifest = {"rule": name}

    def factory(self) -> Callable[[], TargetPolicy]:
        # the score function travels by value (cloudpickle under Ray): a rule, not a file
        return functools.partial(ScoringTarget, self.score_fn,
                                 representations=self.representations, item_ids=self.item_ids,
                                 state_dim=self.state_dim, k=self.k, epsilon=self.epsilon,
                                 pool=self.pool, name=self.name)

    def candidates(self, states: np.ndarray, m: int) -> TargetCandidates:
        scores = np.asarray(self.score_fn(states, self.representations), dtype=np.float64)
        k = max(self.k, m)
        top = np.argpartition(-scores, k - 1, axis=1)[:, :k]
        top_scores = np.take_along_axis(scores, top, axis=1)
        order = np.argsort(-top_scores, axis=1, kind="stable")
        cand_pos = np.take_along_axis(top, order, axis=1).astype(np.int64)
        cand_scores = np.take_along_axis(top_scores, order, axis=1)
        return TargetCandidates(cand_pos, cand_scores, cand_pos[:, :m].copy())


class VersionedBundleTarget(LogBoundTarget):
    """One policy at several catalog versions: bundles of the same ``policy_version`` (its
    ONNX graphs) that ``flair-rec bundle update`` gave different indexes.

    Each logged decision is evaluated against the version it was served with, matched by
    the log's ``index_version``: the candidates come from that version's index, so a target
    never "recommends" an item that did not exist when the decision was made, nor one that
    had been retired. The catalog (positions, representations) is the union of the
    versions' items; an item in several versions must have one representation in all.
    Deterministic targets (``epsilon`` 0) and the ``candidates`` pool only: an
    epsilon-mixing draw over "the catalog" would need each version's own catalog size.
    """

    without_log = "a target of several catalog versions needs each decision's index_version"

    def __init__(self, bundle_dirs: list[str | Path], *, epsilon: float = 0.0,
                 pool: str = "catalog"):
        _check_target_settings(epsilon, pool)
        if epsilon > 0 and pool == "catalog":
            raise UsageError("--policy-versions: an epsilon-mixing target needs "
                             "--target-pool candidates (each version has its own catalog)")
        self.versions = [BundleTarget(path, epsilon=epsilon, pool=pool) for path in bundle_dirs]
        first = self.versions[0]
        by_version: dict[str, BundleTarget] = {}
        for target in self.versions:
            for name in ("policy_version", "state_dim", "id_type"):
                if target.manifest[name] != first.manifest[name]:
                    raise UsageError(f"--policy-versions: {target.name} has {name} "
                                     f"{target.manifest[name]!r}, {first.name} has "
                                     f"{first.manifest[name]!r}; they must be one policy")
            by_version[target.manifest["index_version"]] = target
        self.by_version = by_version
        ids = np.concatenate([t.item_ids for t in self.versions])
        reps = np.concatenate([t.representations for t in self.versions])
        self.item_ids, first_row = np.unique(ids, return_index=True)
        self.representations = reps[first_row]
        for target in self.versions:  # one representation per item id
            positions, _ = self.positions(target.item_ids)
            changed = ~np.all(self.representations[positions] == target.representations, axis=1)
            if changed.any():
                raise UsageError(f"--policy-versions: item {int(target.item_ids[changed][0])} "
                                 f"has another representation in {target.name}; evaluate the "
                                 f"versions separately")
        self.item_keys = self._union_keys()
        self.state_dim, self.k = first.state_dim, first.k
        self.epsilon, self.pool = float(epsilon), pool
        self.name = "bundles:" + ",".join(t.name.removeprefix("bundle:") for t in self.versions)
        self.manifest = {**first.manifest, "index_version": ",".join(by_version)}
        self.catalog_options = first.catalog_options
        self._rebuild = functools.partial(VersionedBundleTarget,
                                          [str(t.name.removeprefix("bundle:"))
                                           for t in self.versions],
                                          epsilon=float(epsilon), pool=pool)

    def _union_keys(self):
        """A string-id policy's keys over the union catalog: ``bundle update`` keeps an item's
        dense id for as long as it is served (new items get new ids), so an id names one key
        in every version; a pair of versions that disagree is refused."""
        if self.versions[0].item_keys is None:
            return None
        from flair_rec.item_keys import KeyMap

        keys = np.empty(self.num_items, dtype=object)
        for target in self.versions:
            positions, _ = self.positions(target.item_ids)
            own = target.item_keys.keys
            seen = keys[positions]
            clash = np.flatnonzero((seen != None) & (seen != own))  # noqa: E711 - object array
            if clash.size:
                p = int(clash[0])
                raise UsageError(f"--policy-versions: item id {int(target.item_ids[p])} is "
                                 f"{own[p]!r} in {target.name} but {seen[p]!r} in another "
                                 "version; evaluate the versions separately")
            keys[positions] = own
        return KeyMap(keys)

    def factory(self) -> Callable[[], TargetPolicy]:
        return self._rebuild

    def candidates_for_log(self, states: np.ndarray, m: int, batch: Any, *,
                           rows: np.ndarray | None = None,
                           slots: np.ndarray | None = None) -> TargetCandidates:
        if batch.schema.get_field_index("index_version") < 0:
            raise UsageError("the decision log has no index_version column")
        versions = np.asarray(["" if v is None else v for v in
                               batch.column("index_version").to_pylist()], dtype=object)
        parts = []
        for version in dict.fromkeys(versions.tolist()):
            target = self.by_version.get(version)
            if target is None:
                raise UsageError(f"column 'index_version': {version!r} is none of the given "
                                 f"bundles' ({', '.join(self.by_version)}); pass the bundle "
                                 f"it was served with in --policy-versions"[:400])
            rows = np.flatnonzero(versions == version)
            own = target.candidates(states[rows], m)  # positions in that version's catalog
            parts.append((rows, self._union(target, own)))
        width = max(c.candidate_pos.shape[1] for _, c in parts)
        out = TargetCandidates(np.full((len(states), width), -1, dtype=np.int64),
                               np.full((len(states), width), -np.inf),
                               np.zeros((len(states), m), dtype=np.int64))
        for rows, cands in parts:
            k = cands.candidate_pos.shape[1]
            out.candidate_pos[rows, :k] = cands.candidate_pos
            out.candidate_scores[rows, :k] = cands.candidate_scores
            out.greedy[rows] = cands.greedy
        return out

    def _union(self, target: BundleTarget, cands: TargetCandidates) -> TargetCandidates:
        """A version's candidates (its positions) in positions of the union catalog."""
        valid = cands.candidate_pos >= 0
        ids = target.item_ids[np.where(valid, cands.candidate_pos, 0)]
        union, _ = self.positions(ids)
        greedy, _ = self.positions(target.item_ids[cands.greedy])
        return TargetCandidates(np.where(valid, union, -1), cands.candidate_scores, greedy)


def load_target(policy: str | Path, *, epsilon: float = 0.0, pool: str = "catalog",
                versions: list[str | Path] | None = None) -> TargetPolicy:
    """A bundle directory (has ``manifest.json``) or a run directory (has ``checkpoint.pt``);
    with ``versions`` (other catalog versions of the bundle) a :class:`VersionedBundleTarget`."""
    path = Path(policy)
    if versions:
        return VersionedBundleTarget([path, *versions], epsilon=epsilon, pool=pool)
    if (path / "manifest.json").exists() and (path / "actor.onnx").exists():
        return BundleTarget(path, epsilon=epsilon, pool=pool)
    if (path / "checkpoint.pt").exists():
        return RunTarget(path, epsilon=epsilon, pool=pool)
    if not path.exists():
        raise UsageError(f"--policy: {path} does not exist")
    raise UsageError(f"--policy: {path} is neither a model bundle (manifest.json + actor.onnx) "
                     "nor a run folder (checkpoint.pt)")
