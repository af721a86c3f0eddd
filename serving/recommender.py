"""``Recommender``: slates from a model bundle with numpy, onnxruntime and faiss only.

One call of :meth:`Recommender.recommend` on a batch of states runs

1. the actor graph: ``state (B,S) -> queries (B,q,D)`` (q = k for FLAIR, 1 for
   the k-NN baselines);
2. one faiss search of the ``B*q`` queries: each query contributes its
   ``neighbours_per_query`` nearest items (1 for FLAIR, k for DDPG k-NN) as
   candidates, ``K = q * neighbours_per_query = k`` per row;
3. the selection graph on the candidates' representations: ``scores (B,K)``;
4. the top ``m`` candidates by score form the slate (optionally ε-mixed,
   with exact propensities from :mod:`flair_rec.propensity`).

Candidates. The package's one candidate rule (``flair_rec.candidates``, the same call
training makes, so a state gets the same candidates from the run folder and from its
bundle): query j fills columns ``j * neighbours_per_query ...`` with its nearest usable
items, ``K = q * neighbours_per_query`` columns per row. Item ids in ``exclude`` (e.g.
items the user has already seen) are never usable: the index is asked for enough
neighbours (``flair_rec.candidates.fetch_size``) that a query whose nearest item is
excluded contributes its nearest *non-excluded* item instead -- the same item a catalog
without the excluded items would give. For slates (``m > 1``) an item an earlier query
took is not usable either, so the row's candidates are distinct; for ``m = 1`` two queries
may list the same item (the slate is its one best-scored item either way).

Fill rule. A query with a non-finite value (NaN / inf from the actor) retrieves
nothing. If a row still has fewer than ``m`` candidates (the index ran out of
non-excluded neighbours, or its queries were not finite), it is filled with the
catalog's first items in bundle order (row order of ``item_ids.npy``) that are
neither excluded nor candidates already, until it has ``m``. The rule is
deterministic given the state and ``exclude``, so the filled items are candidates
like the others: scored by the selection graph, and the propensities (1 for a
greedy slate; the ε-mixing ones otherwise) stay exact. When the catalog less
``exclude`` holds fewer than ``m`` items, ``recommend`` raises ``UsageError``.
So a slate never holds the padding id ``-1``.

Scores. A non-finite selection score ranks below every finite one; the arrays
keep it as ``-inf`` / NaN, and the HTTP app, the decision log and the CLI write it
as null (JSON and Parquet never get a non-finite number).

Item ids. :class:`Recommendation` speaks the catalog's own ids, as the CLI and the HTTP
app do: ``item_ids`` / ``candidate_ids`` are int64 for an int64-id catalog and the strings
of a string-id catalog (``manifest.id_type == "string"``; None pads candidates there).
The bundle's rows (positions in ``item_ids.npy`` / ``representations.npy``) are
``item_positions`` / ``candidate_positions``. Integer ids stay int64 end to end:
``exclude`` is parsed as integers (never through float64, which cannot tell ids apart
above 2^53; :mod:`flair_rec.serving.exclude`). ``exclude`` ids the catalog does not hold
(an item retired by ``bundle update``) are ignored and counted (``excluded_unknown``), or
refused with ``strict_exclude=True``.

Batching. :meth:`Recommender.recommend_many` answers several requests (each its own
states, ``m``, ``exclude`` and ε) with one actor and one selection call; each request's
faiss search is its own call, so every answer is the one :meth:`Recommender.recommend`
gives for that request alone (the HTTP app's micro-batching relies on it; tested).

Never imports torch (tested in a process where ``import torch`` fails).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from flair_rec import candidates as candidate_rule
from flair_rec.errors import BundleError, UsageError
from flair_rec.id_map import IdMap
from flair_rec.serving.bundle import Bundle, BundleManifest, load_bundle
from flair_rec.serving.exclude import exclusions

PROBE_BATCH = 2
"""States of the probe run that opening a bundle makes (every output shape checked)."""


@dataclass
class Recommendation:
    """Slates for a batch of B states (``K`` = candidate slots, padded at the end).

    Ids are the catalog's own: int64 arrays for an int64-id catalog (candidates ``-1``
    padded), object arrays of strings for a string-id catalog (candidates None padded).
    Positions are rows of the bundle (``item_ids.npy`` / ``representations.npy``).
    """

    item_ids: np.ndarray  # (B, m) slate item ids, in slate order
    scores: np.ndarray  # (B, m) float32 selection Q of each slate item
    candidate_ids: np.ndarray  # (B, K) retrieved candidates, padded at the end
    candidate_scores: np.ndarray  # (B, K) float32 selection Q of each candidate, -inf padded
    slate_pscore: np.ndarray  # (B,) float64 probability of the whole slate
    pscore_item_position: np.ndarray  # (B, m) float64 marginal probability per position
    epsilon: float  # exploration used
    pscore_cascade: np.ndarray | None = None  # (B, m) float64 P(slate[:j+1]); last = slate_pscore
    item_positions: np.ndarray | None = None  # (B, m) int64 bundle rows of the slate items
    candidate_positions: np.ndarray | None = None  # (B, K) int64 bundle rows, -1 padded
    excluded_unknown: np.ndarray | None = None  # (B,) int64 exclude ids the catalog lacks

    def __len__(self) -> int:
        return int(self.item_ids.shape[0])


@dataclass
class SlateRequest:
    """One checked request of :meth:`Recommender.recommend_many` (:meth:`Recommender.request`)."""

    states: np.ndarray  # (b, S) float32, finite
    m: int
    excluded: list[np.ndarray] | None  # per row: the bundle ids to exclude the catalog holds
    excluded_unknown: np.ndarray  # (b,) int64: exclude ids of each row the catalog lacks
    fetch: int  # neighbours asked from the index per query
    epsilon: float = 0.0
    rng: np.random.Generator | None = None
    rows: int = field(init=False)  # b

    def __post_init__(self) -> None:
        self.rows = int(self.states.shape[0])

    def __len__(self) -> int:
        return self.rows


class Recommender:
    """Serve slates from a bundle (see the module docstring for the algorithm).

    ``faiss_threads``: OpenMP threads of each faiss search (1 by default: a request's few
    queries cost less than waking a thread pool, benchmarks/RESULTS.md "Serving");
    ``intra_op_threads``: onnxruntime's threads per graph. Not thread-safe: call it from
    one thread at a time (the HTTP app has one compute thread per worker process).
    """

    def __init__(
        self,
        bundle_dir: str | Path,
        *,
        intra_op_threads: int = 1,
        faiss_threads: int = 1,
        ef_search: int | None = None,
        explore_pool: str = "catalog",
        strict_exclude: bool = False,
    ) -> None:
        import faiss
        import onnxruntime as ort

        from flair_rec.threads import onnx_session_options

        if explore_pool not in ("catalog", "candidates"):
            raise UsageError(f"explore_pool must be 'catalog' or 'candidates', "
                             f"got {explore_pool!r}")
        for name, value in (("intra_op_threads", intra_op_threads),
                            ("faiss_threads", faiss_threads)):
            if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= 256:
                raise UsageError(f"{name} must be an integer in 1..256, got {value!r}")
        self.bundle: Bundle = load_bundle(bundle_dir)
        self.manifest: BundleManifest = self.bundle.manifest
        self.explore_pool = explore_pool
        self.strict_exclude = bool(strict_exclude)
        self.intra_op_threads = int(intra_op_threads)
        options = onnx_session_options(self.intra_op_threads)
        providers = ["CPUExecutionProvider"]
        try:
            self._actor = ort.InferenceSession(str(self.bundle.actor_path), options,
                                               providers=providers)
            self._selection = ort.InferenceSession(str(self.bundle.selection_path), options,
                                                   providers=providers)
        except Exception as exc:  # onnxruntime raises its own Fail/InvalidGraph types
            raise BundleError(f"{self.bundle.directory}: cannot open the ONNX graphs "
                              f"({str(exc).splitlines()[0]})") from exc
        self._check_graphs()
        self._actor_input = self._actor.get_inputs()[0].name
        self._actor_output = self._actor.get_outputs()[0].name
        sel_inputs = self._selection.get_inputs()
        self._sel_state, self._sel_items = sel_inputs[0].name, sel_inputs[1].name
        self._sel_output = self._selection.get_outputs()[0].name

        m = self.manifest
        self.state_dim, self.dim, self.k = m.state_dim, m.dim, m.k
        self.num_queries = m.num_queries
        # OpenMP thread counts belong to the calling thread: recommend_many sets this one
        # in whichever thread calls it (the HTTP app's compute thread, not the loader's).
        self.faiss_threads = int(faiss_threads)
        self._set_faiss_threads = faiss.omp_set_num_threads
        self.num_items = m.num_items
        self.neighbours_per_query = m.neighbours_per_query
        self.item_ids = self.bundle.item_ids  # (N,) int64
        self.item_keys = self.bundle.item_keys  # KeyMap of a string-id catalog, else None
        self.representations = self.bundle.representations  # (N, D) float32
        self.index = self.bundle.index
        ef = ef_search if ef_search is not None else self.manifest.index.get("efSearch")
        if ef is not None and "hnsw" in str(self.manifest.index.get("kind", "")).lower():
            faiss.ParameterSpace().set_index_parameter(self.index, "efSearch", int(ef))
        self.id_map = IdMap(self.item_ids)  # item id <-> row position
        self.last_timings: dict[str, float] = {}  # seconds per stage of the last call
        self._probe()

    # ------------------------------------------------------------------ checks
    def _check_graphs(self) -> None:
        m = self.manifest
        actor_in, actor_out = self._actor.get_inputs(), self._actor.get_outputs()
        sel_in, sel_out = self._selection.get_inputs(), self._selection.get_outputs()
        if len(actor_in) != 1 or len(actor_out) != 1:
            raise BundleError(f"{self.bundle.actor_path}: expected 1 input and 1 output, got "
                              f"{len(actor_in)} and {len(actor_out)}")
        if len(sel_in) != 2 or len(sel_out) != 1:
            raise BundleError(f"{self.bundle.selection_path}: expected 2 inputs and 1 output, "
                              f"got {len(sel_in)} and {len(sel_out)}")
        _check_shape(self.bundle.actor_path, "state", actor_in[0].shape, [None, m.state_dim])
        _check_shape(self.bundle.actor_path, "queries", actor_out[0].shape,
                     [None, m.num_queries, m.dim])
        if m.num_queries * m.neighbours_per_query != m.k:
            raise BundleError(f"{self.bundle.directory / 'manifest.json'}: num_queries "
                              f"{m.num_queries} x neighbours_per_query {m.neighbours_per_query} "
                              f"!= k {m.k}")
        _check_shape(self.bundle.selection_path, "state", sel_in[0].shape, [None, m.state_dim])
        _check_shape(self.bundle.selection_path, "items", sel_in[1].shape, [None, None, m.dim])

    def _probe(self) -> None:
        """Run both graphs once on a probe batch and check what they return: a graph whose
        declared shapes are right but whose outputs are not (a hand-edited bundle) is refused
        here, at load or reload, instead of failing every request."""
        states = np.zeros((PROBE_BATCH, self.state_dim), dtype=np.float32)
        items = np.broadcast_to(self.representations[:1], (PROBE_BATCH, self.k, self.dim))
        for path, session, feeds, want in (
                (self.bundle.actor_path, self._actor, {self._actor_input: states},
                 (PROBE_BATCH, self.num_queries, self.dim)),
                (self.bundle.selection_path, self._selection,
                 {self._sel_state: states, self._sel_items: np.ascontiguousarray(items)},
                 (PROBE_BATCH, self.k))):
            try:
                outputs = session.run(None, feeds)
            except Exception as exc:  # onnxruntime's own error types
                raise BundleError(f"{path}: fails on a probe batch of {PROBE_BATCH} states "
                                  f"({str(exc).splitlines()[0][:200]})") from exc
            got = outputs[0]
            if got.shape != want or got.dtype != np.float32:
                raise BundleError(f"{path}: returns {got.dtype} {tuple(got.shape)} for a probe "
                                  f"batch of {PROBE_BATCH} states, expected float32 {want}")

    def positions(self, item_ids: np.ndarray) -> np.ndarray:
        """Bundle item ids (any shape, all in the catalog) -> rows of representations."""
        return self.id_map.known_positions(item_ids)

    # --------------------------------------------------------------- recommend
    def recommend(
        self,
        states: np.ndarray | Sequence[float] | Sequence[Sequence[float]],
        m: int = 1,
        exclude: Sequence | None = None,
        *,
        epsilon: float = 0.0,
        rng: np.random.Generator | None = None,
    ) -> Recommendation:
        """Slates of ``m`` items for each state.

        ``states``: ``(B, S)`` (or one state ``(S,)``), finite floats.
        ``exclude``: item ids never to recommend (the catalog's own ids) -- one sequence
        per row, or one flat sequence applied to every row; ids the catalog does not hold
        are ignored and counted in ``excluded_unknown`` (``UsageError`` with
        ``strict_exclude``).
        ``epsilon``: ε-mixing exploration (docs/propensities.md) with exact propensities;
        ``rng`` is required when ``epsilon > 0``.
        """
        request = self.request(states, m, exclude, epsilon=epsilon, rng=rng)
        return self.recommend_many([request])[0]

    def request(self, states, m: int = 1, exclude: Sequence | None = None, *,
                epsilon: float = 0.0, rng: np.random.Generator | None = None) -> SlateRequest:
        """Check one request (``UsageError`` naming what is wrong) for :meth:`recommend_many`."""
        states = self._check_states(states)
        batch = states.shape[0]
        if isinstance(m, bool) or not isinstance(m, (int, np.integer)) or not 1 <= m <= self.k:
            raise UsageError(f"m must be an integer in 1..{self.k} (the bundle's k), got {m!r}")
        if not 0.0 <= float(epsilon) <= 1.0:
            raise UsageError(f"epsilon must be in [0, 1], got {epsilon!r}")
        if epsilon > 0 and rng is None:
            raise UsageError("epsilon > 0 needs an rng (numpy Generator) for exploration")
        excluded, unknown = exclusions(exclude, batch, id_map=self.id_map,
                                       item_keys=self.item_keys, strict=self.strict_exclude)
        max_excluded = max((len(row) for row in excluded), default=0) if excluded else 0
        self._check_enough_items(excluded, int(m))
        return SlateRequest(states=states, m=int(m), excluded=excluded, excluded_unknown=unknown,
                            fetch=self.fetch_size(int(m), max_excluded), epsilon=float(epsilon),
                            rng=rng)

    def recommend_many(self, requests: Sequence[SlateRequest]) -> list[Recommendation]:
        """The answers to several checked requests, each the one :meth:`recommend` gives it
        alone: one actor and one selection call over all their states, one faiss search per
        request (a search's answer can depend on its batch), each request's own ``m``,
        ``exclude`` and ε. ``last_timings`` holds the stages of this call."""
        self._set_faiss_threads(self.faiss_threads)  # this thread's OpenMP setting
        clock = time.perf_counter
        # one request, the common case, skips the per-request slicing and lists: 1.24 against
        # 1.27-1.28 of the minimal pipeline when it went through the loop (same machine)
        single = len(requests) == 1
        states = requests[0].states if single else np.concatenate([r.states for r in requests])
        t0 = clock()
        queries = self._actor.run([self._actor_output], {self._actor_input: states})[0]
        t1 = clock()  # queries: (B, q, D) float32; each request's rows are searched on their own
        all_finite = _all_finite(queries)
        if single:
            candidate_ids, complete, search = self._retrieve(requests[0], queries, all_finite)
        else:
            found, start = [], 0
            for r in requests:
                found.append(self._retrieve(r, queries[start: start + r.rows], all_finite))
                start += r.rows
            candidate_ids = np.concatenate([ids for ids, _, _ in found])  # (B, K)
            complete = all(full for _, full, _ in found)
            search = sum(seconds for _, _, seconds in found)
        valid = None if complete else candidate_ids >= 0  # None: every slot holds an item
        if valid is None:
            candidate_pos = self.positions(candidate_ids)
            items = self.representations[candidate_pos]  # (B, K, D)
        else:
            candidate_pos = np.where(valid, self.positions(
                np.where(valid, candidate_ids, self.item_ids[0])), -1)
            items = self.representations[np.maximum(candidate_pos, 0)]
        t2 = clock()
        candidate_scores = self._selection.run(
            [self._sel_output], {self._sel_state: states, self._sel_items: items})[0]  # float32
        t3 = clock()
        if valid is not None:
            candidate_scores = np.where(valid, candidate_scores, np.float32(-np.inf))
        if single:
            out = [self._slate(requests[0], candidate_pos, candidate_scores, valid)]
        else:
            out, start = [], 0
            for r in requests:
                rows = slice(start, start + r.rows)
                start += r.rows
                out.append(self._slate(r, candidate_pos[rows], candidate_scores[rows],
                                       None if valid is None else valid[rows]))
        self.last_timings = {"actor": t1 - t0, "search": search,
                             "candidates": t2 - t1 - search, "selection": t3 - t2,
                             "slate": clock() - t3}
        return out

    def _retrieve(self, r: SlateRequest, queries: np.ndarray,
                  all_finite: bool) -> tuple[np.ndarray, bool, float]:
        """One request's faiss search and candidate rule: its queries ``(b, q, D)`` (rows of
        the actor's output, C-contiguous) -> ``(b, K)`` candidate ids, whether every slot
        holds an item, and the search's seconds."""
        b, q = r.rows, self.num_queries
        flat = queries.reshape(b * q, self.dim)
        finite = None if all_finite else np.isfinite(flat).all(axis=1)  # (b*q,)
        if finite is not None:
            flat = np.where(finite[:, None], flat, np.float32(0.0))
        start = time.perf_counter()
        _, neighbour_ids = self.index.search(flat, r.fetch)  # (b*q, fetch), -1 = none
        seconds = time.perf_counter() - start
        if finite is not None:
            neighbour_ids[~finite] = -1  # a non-finite query retrieves nothing
        ids, complete = self._candidates(neighbour_ids.reshape(b, q, r.fetch), r.excluded, r.m)
        return ids, complete, seconds

    def _slate(self, r: SlateRequest, candidate_pos: np.ndarray, candidate_scores: np.ndarray,
               valid: np.ndarray | None) -> Recommendation:
        """One request's slate from its scored candidates: top ``m`` (ties to the earlier
        candidate; non-finite scores rank last, padding after them) or ε-mixing.
        ``valid``: which slots hold an item (None: all of them)."""
        m, batch = r.m, r.rows
        if r.epsilon > 0:
            return self._explore(r, candidate_pos, candidate_scores)
        if not _all_finite(candidate_scores):
            if valid is None:
                valid = candidate_pos >= 0
            key = np.where(np.isfinite(candidate_scores), -candidate_scores.astype(np.float64),
                           np.finfo(np.float64).max)
            order = np.argsort(np.where(valid, key, np.inf), axis=1, kind="stable")[:, :m]
        elif m == 1 and batch == 1:  # one user, one item: views, no fancy indexing
            best = int(candidate_scores[0].argmax())  # first max wins
            return self._answer(r, candidate_pos[:, best: best + 1],
                                candidate_scores[:, best: best + 1], candidate_pos,
                                candidate_scores, **_greedy_pscores(1, 1))
        elif m == 1:
            rows = np.arange(batch)
            best = np.argmax(candidate_scores, axis=1)  # first max wins
            return self._answer(r, candidate_pos[rows, best][:, None],
                                candidate_scores[rows, best][:, None], candidate_pos,
                                candidate_scores, **_greedy_pscores(batch, 1))
        else:
            order = np.argsort(-candidate_scores, axis=1, kind="stable")[:, :m]  # (B, m)
        return self._answer(r, np.take_along_axis(candidate_pos, order, axis=1),
                            np.take_along_axis(candidate_scores, order, axis=1), candidate_pos,
                            candidate_scores, **_greedy_pscores(batch, m))

    def _answer(self, r: SlateRequest, slate_pos, slate_scores, candidate_pos,
                candidate_scores, **pscores) -> Recommendation:
        """A :class:`Recommendation` in the catalog's own ids, positions beside them."""
        return Recommendation(
            item_ids=self.catalog_ids(slate_pos), scores=slate_scores,
            candidate_ids=self.catalog_ids(candidate_pos), candidate_scores=candidate_scores,
            item_positions=slate_pos, candidate_positions=candidate_pos,
            excluded_unknown=r.excluded_unknown, **pscores)

    def catalog_ids(self, positions: np.ndarray) -> np.ndarray:
        """Bundle rows (any shape, ``-1`` = none) -> the catalog's own ids: int64 (``-1``
        kept), or the strings of a string-id catalog in an object array (None for ``-1``)."""
        if self.item_keys is None:
            return self.id_map.ids(positions)
        positions = np.asarray(positions, dtype=np.int64)
        none = positions < 0
        safe = np.where(none, 0, positions) if none.any() else positions
        keys = self.item_keys.keys[safe]
        if none.any():
            keys[none] = None
        return keys

    def fetch_size(self, m: int, max_excluded: int = 0) -> int:
        """Neighbours asked from the index per query for slate size ``m`` when a row
        excludes ``max_excluded`` ids: the work of a request is ``B * q * fetch_size``."""
        return candidate_rule.fetch_size(self.neighbours_per_query, self.num_queries,
                                         distinct=self._distinct(m), num_excluded=max_excluded,
                                         num_items=self.num_items)

    def _check_enough_items(self, excluded: list[np.ndarray] | None, m: int) -> None:
        """UsageError when the catalog less a row's exclusions has fewer than ``m`` items."""
        if self.num_items < m:
            raise UsageError(f"m={m} is larger than the catalog's {self.num_items} items")
        if excluded is None or self.num_items - max(len(row) for row in excluded) >= m:
            return
        for b, row in enumerate(excluded):
            left = self.num_items - len(row)
            if left < m:
                raise UsageError(f"exclude row {b} leaves {left} of the catalog's "
                                 f"{self.num_items} items, fewer than m={m}")

    def _check_states(self, states) -> np.ndarray:
        try:
            array = np.asarray(states, dtype=np.float32)
        except (TypeError, ValueError) as exc:
            raise UsageError(f"states must be numbers, got {type(states).__name__}") from exc
        if array.ndim == 1:
            array = array[None, :]
        if array.ndim != 2 or array.shape[1] != self.state_dim or array.shape[0] == 0:
            raise UsageError(f"states must have shape (B, {self.state_dim}) (manifest state_dim), "
                             f"got {tuple(np.shape(states))}")
        if not _all_finite(array):
            row = int(np.argwhere(~np.isfinite(array))[0, 0])
            raise UsageError(f"states row {row} has NaN or infinite values")
        return array if array.flags.c_contiguous else np.ascontiguousarray(array)

    def public_ids(self, item_ids: np.ndarray) -> list:
        """Bundle item ids (any shape, ``-1`` = none) as the catalog's own ids, nested lists:
        ints, or the strings of a string-id catalog; ``-1`` becomes None for strings."""
        ids = np.asarray(item_ids, dtype=np.int64)
        if self.item_keys is None:
            return ids.tolist()
        valid = ids >= 0
        return self.catalog_ids(np.where(valid, self.positions(np.where(
            valid, ids, self.item_ids[0])), -1)).tolist()

    def key_lists(self, rows: list[np.ndarray]):
        """Rows of bundle positions -> a pyarrow list<string> of their string ids (a decision
        log's ``slate_keys`` / ``candidate_keys``); None for an int64-id catalog."""
        if self.item_keys is None:
            return None
        return self.item_keys.ragged_lists([np.asarray(row, dtype=np.int64) for row in rows])

    def _candidates(self, neighbour_ids: np.ndarray, excluded: list[np.ndarray] | None,
                    m: int) -> tuple[np.ndarray, bool]:
        """``(B, q, fetch)`` neighbour ids -> ``(B, K)`` candidate ids by the package's one
        candidate rule (``flair_rec.candidates``, as in training), and whether every slot
        holds an item; a row left with fewer than ``m`` (a non-finite query retrieved
        nothing) gets the catalog's first free items in its empty columns."""
        candidates = candidate_rule.candidates(
            neighbour_ids, per_query=self.neighbours_per_query,
            distinct=self._distinct(m), exclude=excluded)
        if _smallest(candidates) >= 0:
            return candidates, True
        short = np.flatnonzero((candidates >= 0).sum(axis=1) < m)
        for b in short:  # rare
            have = [int(c) for c in candidates[b] if c >= 0]
            empty = np.flatnonzero(candidates[b] < 0)
            fill = self._catalog_fill(have, None if excluded is None else excluded[b],
                                      m - len(have))
            candidates[b, empty[: len(fill)]] = fill
        return candidates, False

    def _distinct(self, m: int) -> bool:
        """Whether a request of slate size ``m`` takes distinct candidates (the rule's flag)."""
        return m > 1 and self.num_queries > 1

    def _catalog_fill(self, have: list[int], excluded: np.ndarray | None,
                      count: int) -> list[int]:
        """The first ``count`` item ids in bundle order not in ``have`` nor ``excluded``."""
        banned = np.asarray(have, dtype=np.int64)
        if excluded is not None and len(excluded):
            banned = np.concatenate([banned, excluded])
        head = self.item_ids[: min(self.num_items, count + len(banned))]
        free = head[~np.isin(head, banned)]
        return [int(item) for item in free[:count]]

    def _explore(self, r: SlateRequest, candidate_pos: np.ndarray,
                 candidate_scores: np.ndarray) -> Recommendation:
        """ε-mixing slates with exact propensities (``flair_rec.propensity``, in positions)."""
        from flair_rec.propensity import sample_slates

        exclude_pos = None
        if r.excluded is not None:
            exclude_pos = [self.positions(row) for row in r.excluded]
        ranking_scores = np.where(np.isfinite(candidate_scores), candidate_scores, -np.inf)
        sample = sample_slates(candidate_pos, ranking_scores, m=r.m, epsilon=r.epsilon,
                               pool=self.explore_pool, num_items=self.num_items, rng=r.rng,
                               exclude=exclude_pos)
        slate_pos = sample.slate  # (B, m) positions
        # An explored catalog item need not be a candidate: score the slate itself.
        items = self.representations[slate_pos]  # (B, m, D)
        scores = self._selection.run(
            [self._sel_output], {self._sel_state: r.states, self._sel_items: items})[0]
        return self._answer(r, slate_pos, scores.astype(np.float32), candidate_pos,
                            candidate_scores, slate_pscore=sample.slate_pscore,
                            pscore_item_position=sample.pscore_item_position,
                            pscore_cascade=sample.pscore_cascade, epsilon=r.epsilon)

    def contains(self, item_ids: np.ndarray) -> np.ndarray:
        """Whether each bundle item id is in the catalog. Same shape, bool."""
        return self.id_map.contains(item_ids)

    # ---------------------------------------------------------------- metadata
    def metadata(self) -> dict:
        """What ``GET /v1/metadata`` shows: the manifest plus the serving settings."""
        info = self.manifest.to_dict()
        info.update(explore_pool=self.explore_pool, faiss_threads=self.faiss_threads,
                    ort_threads=self.intra_op_threads, strict_exclude=self.strict_exclude)
        return info


def _greedy_pscores(batch: int, m: int) -> dict[str, np.ndarray]:
    """The propensities of greedy slates: every one is certain."""
    return {"slate_pscore": _ones((batch,)), "pscore_item_position": _ones((batch, m)),
            "pscore_cascade": _ones((batch, m)), "epsilon": 0.0}


# The one-user path makes a handful of tiny arrays per call, where numpy's Python-level
# wrappers (np.ones, ndarray.sum, ndarray.min, np.argmax) cost several times the C call
# under them (benchmarks/RESULTS.md "Serving for production"): these go around them.
_SMALL = 16
"""Up to this many values a Python pass over ``tolist()`` beats numpy's reductions (at 32 the
two cost the same, 1.7 us; at 4 the list is 3-4x cheaper)."""


def _ones(shape: tuple[int, ...]) -> np.ndarray:
    """``np.ones(shape)`` (float64) without its Python-level fill."""
    array = np.empty(shape)
    array.fill(1.0)
    return array


def _all_finite(array: np.ndarray) -> bool:
    """``np.isfinite(array).all()``, exact, without ``ndarray.all``'s Python wrapper. A small
    float32 array: its sum in float64 is finite exactly when every value is (NaN and inf
    carry through a sum, and float32 values cannot add up to a float64 overflow); else the
    bool mask's bytes searched for a zero (C speed)."""
    if array.size <= _SMALL and array.dtype == np.float32:
        return math.isfinite(sum(array.ravel().tolist()))
    return b"\x00" not in np.isfinite(array).tobytes()


def _smallest(array: np.ndarray) -> int:
    """The smallest value of an int array (``array.min()`` without its Python wrapper)."""
    if array.size <= _SMALL:
        return min(array.ravel().tolist())
    return int(np.minimum.reduce(array, axis=None))


def _check_shape(path: Path, name: str, shape: list, expected: list) -> None:
    if len(shape) != len(expected):
        raise BundleError(f"{path}: '{name}' has rank {len(shape)}, expected {len(expected)}")
    for got, want in zip(shape, expected, strict=True):
        if want is not None and isinstance(got, int) and got != want:
            raise BundleError(f"{path}: '{name}' has shape {shape}, expected {expected} "
                              f"(None = any)")
