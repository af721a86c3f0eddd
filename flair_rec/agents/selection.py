"""What every retrieval agent shares: candidate retrieval (faiss), the selection Q-network
with its TD update, and acting from queries (exploration + exact propensities).

Selection Q TD target::

    y = r + gamma * (1 - d) * max_{a' in A'(s')} Q_sel_targ(s', c_a')

with ``A'(s')`` the candidates retrieved by the agent's *target* actors at ``s'``. The
same ``y`` is what FLAIR's cascaded critics regress. For slates (m > 1) the selection Q
scores single items; each slate item is trained towards the slate's ``y`` (the reward of
the slate is shared by its items -- simple and unbiased for which slate was good, at the
price of not crediting the clicked position).

Acting (discrete): queries ``(B, q, D)`` -> candidates ``(B, k)`` (1-NN of each query,
or the k nearest items of one query for the k-NN baselines) -> selection scores ``(B, k)``
-> ε-mixing slate by ``flair_rec.propensity.sample_slates``. Propensities are exact
unless Gaussian query noise was added (then ``None``, docs/propensities.md). Continuous envs: the
candidates are the queries themselves, the executed action is the arg-max candidate (or,
with probability ε, a uniform one); no propensities.
"""

from __future__ import annotations

import contextlib
import copy
import threading
from collections.abc import Callable, Iterator

import numpy as np
import torch
from torch import nn

from flair_rec import candidates as candidate_rule
from flair_rec.catalog import ItemCatalog
from flair_rec.errors import ConfigError
from flair_rec.networks import SelectionQNetwork, initialize
from flair_rec.profiling import stage
from flair_rec.propensity import sample_slates
from flair_rec.replay import Batch
from flair_rec.spec import AgentConfig, Decision, EnvSpec
from flair_rec.utils import linear_schedule, polyak_update


@contextlib.contextmanager
def frozen(module: nn.Module) -> Iterator[None]:
    """Temporarily stop gradients into ``module`` (an actor loss through a critic)."""
    flags = [p.requires_grad for p in module.parameters()]
    for p in module.parameters():
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p, flag in zip(module.parameters(), flags, strict=True):
            p.requires_grad_(flag)


def clip_and_step(optimizer: torch.optim.Optimizer, loss: torch.Tensor, params: list,
                  max_norm: float, *, name: str = "update/other") -> None:
    """zero_grad, backward, optional global-norm clipping, step; timed as the stages
    ``{name}/backward`` and ``{name}/optimiser`` (``flair_rec.profiling``)."""
    optimizer.zero_grad(set_to_none=True)
    with stage(f"{name}/backward"):
        loss.backward()
    with stage(f"{name}/optimiser"):
        if max_norm > 0:
            nn.utils.clip_grad_norm_(params, max_norm, foreach=True)
        optimizer.step()


def adam(params, lr: float) -> torch.optim.Optimizer:  # noqa: ANN001 - parameters
    """Adam with the fused CPU kernel: the same update as the default per-tensor loop, ~3x
    faster on the k-member weights (it was ~10% of a FLAIR update)."""
    return torch.optim.Adam(params, lr=lr, fused=True)


def save_parts(owner: object, names: tuple[str, ...]) -> dict:
    """``{name: owner.<name>.state_dict()}`` for the modules / optimisers an agent declares."""
    return {name: getattr(owner, name).state_dict() for name in names}


def load_parts(owner: object, names: tuple[str, ...], state: dict) -> None:
    """Restore what ``save_parts`` returned."""
    for name in names:
        getattr(owner, name).load_state_dict(state[name])


def agent_state(agent, *owners: object) -> dict:  # noqa: ANN001 - a RetrievalCore agent
    """The ``state_dict`` of an agent built on ``RetrievalCore``: the ``PARTS`` of each of
    ``owners`` (the agent, its actor-training part), the selection learner, the RNG and the
    update counter."""
    state: dict = {}
    for owner in owners:
        state.update(save_parts(owner, owner.PARTS))
    return {**state, "selection": agent.core.selection.state_dict(),
            "rng": agent.rng.bit_generator.state, "updates": agent.updates}


def load_agent_state(agent, state: dict, *owners: object) -> None:  # noqa: ANN001
    """Restore what :func:`agent_state` returned."""
    for owner in owners:
        load_parts(owner, owner.PARTS, state)
    agent.core.selection.load_state_dict(state["selection"])
    agent.rng.bit_generator.state = state["rng"]
    agent.updates = int(state["updates"])


def flat_state(obs: np.ndarray | torch.Tensor, state_dim: int) -> torch.Tensor:
    """Observations ``(B, *obs_shape)`` -> float32 ``(B, S)`` tensor."""
    tensor = torch.as_tensor(np.asarray(obs) if not torch.is_tensor(obs) else obs)
    return tensor.reshape(-1, state_dim).to(torch.float32)


def conservative_penalty(logged_q: torch.Tensor, other_q: torch.Tensor) -> torch.Tensor:
    """CQL's regulariser (Kumar et al. 2020, CQL(H) for discrete actions), over a sampled set
    of items instead of the whole catalog: the mean over the batch of
    ``logsumexp_{c in logged + others} Q(s, c) - mean_logged Q(s, a)``.

    ``logged_q (B, m)``: Q of the logged item(s); ``other_q (B, n)``: Q of the other items
    (the policy's candidates, uniform catalog draws). Minimising it pushes Q down where the
    policy would look and up on what was logged, so items the log never supports cannot
    out-score the logged ones by extrapolation alone."""
    every = torch.cat([logged_q, other_q], dim=1)  # (B, m + n)
    return (torch.logsumexp(every, dim=1) - logged_q.mean(dim=1)).mean()


class SelectionLearner:
    """The selection Q-network, its target copy, its optimiser and its TD update."""

    def __init__(self, spec: EnvSpec, config: AgentConfig) -> None:
        self.config = config
        self.logistic = config.selection_link == "logistic"
        self.q = SelectionQNetwork(spec, config)
        initialize(self.q, config.init, config.init_std)
        self.q_target = copy.deepcopy(self.q).requires_grad_(False)
        self.optimizer = adam(self.q.parameters(), lr=config.lr)

    @torch.no_grad()
    def td_target(self, rewards: torch.Tensor, terminated: torch.Tensor,
                  next_state: torch.Tensor, next_items: torch.Tensor) -> torch.Tensor:
        """``r + gamma (1 - d) max_n Q_targ(s', items)``; ``next_items (B, n, D)`` -> ``(B,)``."""
        next_q = self.q_target(next_state, next_items).max(dim=1).values  # (B,)
        return rewards + self.config.gamma * (1.0 - terminated) * next_q

    def update(self, state: torch.Tensor, action_items: torch.Tensor,
               target: torch.Tensor, *, conservative_items: torch.Tensor | None = None,
               conservative_weight: float = 0.0) -> dict[str, float]:
        """Regress ``Q(s, c_a)`` for every executed item ``action_items (B, m, D)`` on ``target
        (B,)``; then polyak-update the target network.

        ``conservative_items (B, n, D)`` with ``conservative_weight`` > 0 (training from logs):
        the loss also holds the CQL penalty (:func:`conservative_penalty`)."""
        with stage("update/selection/forward"):
            q = self.q(state, action_items)  # (B, m)
        targets = target[:, None].expand_as(q)
        if self.logistic:
            if bool(((target < 0) | (target > 1)).any()):
                raise ConfigError("agent.selection_link='logistic' needs rewards in [0, 1]; "
                                  f"a batch holds {float(target.min())}..{float(target.max())}")
            loss = nn.functional.binary_cross_entropy_with_logits(q, targets)
        else:
            loss = nn.functional.mse_loss(q, targets)
        metrics = {}
        if conservative_items is not None and conservative_weight > 0:
            penalty = conservative_penalty(q, self.q(state, conservative_items))
            loss = loss + conservative_weight * penalty
            metrics["losses/cql_penalty"] = float(penalty.detach())
        clip_and_step(self.optimizer, loss, list(self.q.parameters()), self.config.grad_clip,
                      name="update/selection")
        with stage("update/polyak"):
            polyak_update(self.q.parameters(), self.q_target.parameters(), self.config.tau)
        return {
            "losses/selection": float(loss.detach()),
            "charts/q_mean": float(self.value(q.detach()).mean()),
            "charts/target_mean": float(target.mean()),
            **metrics,
        }

    def value(self, scores: torch.Tensor) -> torch.Tensor:
        """The selection Q's scores as values: the scores, or their sigmoid (logistic link)."""
        return scores.sigmoid() if self.logistic else scores

    def state_dict(self) -> dict:
        return {"q": self.q.state_dict(), "q_target": self.q_target.state_dict(),
                "optimizer": self.optimizer.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.q.load_state_dict(state["q"])
        self.q_target.load_state_dict(state["q_target"])
        self.optimizer.load_state_dict(state["optimizer"])


_BLOCK = 128  # items per block of the exact arg-min


def _first_argmin(scores: torch.Tensor) -> torch.Tensor:
    """Row-wise arg-min ``(c, N')`` -> ``(c,)``, N' a multiple of ``_BLOCK``; the first index
    of the minimum, like ``argmin``, in about a third of its time on CPU: a vectorised
    ``amin`` per block, then ``argmin`` over the block minima and inside the winning block."""
    rows = scores.shape[0]
    blocks = scores.view(rows, -1, _BLOCK)  # (c, N'/b, b)
    best = blocks.amin(dim=2).argmin(dim=1)  # (c,) first block holding the row minimum
    inside = blocks[torch.arange(rows), best].argmin(dim=1)  # (c,)
    return best * _BLOCK + inside


def _smallest(scores: torch.Tensor, n: int) -> torch.Tensor:
    """Row-wise indices of the ``n`` smallest of ``(c, N')`` (N' a multiple of ``_BLOCK``), in
    ascending order: the same items as ``topk(n, largest=False)``, up to exact ties, in a
    fraction of its time. The n smallest lie in at most n blocks, and those blocks have the
    n smallest block minima; ``topk`` runs over their ``n * _BLOCK`` items only."""
    rows, width = scores.shape
    blocks = scores.view(rows, -1, _BLOCK)  # (c, N'/b, b)
    if n * _BLOCK >= width:
        return torch.topk(scores, n, dim=1, largest=False).indices
    best_blocks = torch.topk(blocks.amin(dim=2), n, dim=1, largest=False).indices  # (c, n)
    pooled = blocks[torch.arange(rows)[:, None], best_blocks].reshape(rows, -1)  # (c, n*b)
    inside = torch.topk(pooled, n, dim=1, largest=False).indices  # (c, n) into pooled
    block_of = best_blocks.gather(1, inside // _BLOCK)
    return block_of * _BLOCK + inside % _BLOCK


def index_params(config: AgentConfig, num_items: int) -> dict[str, int]:
    """The faiss parameters of ``config``'s training index (its non-zero ``index_*``
    settings that apply to the kind ``index_kind`` resolves to at ``num_items``)."""
    from flair_rec.catalog.index import resolve_index_kind

    kind = resolve_index_kind(config.index_kind, num_items)
    wanted = {"ivf": {"nlist": config.index_nlist, "nprobe": config.index_nprobe},
              "hnsw": {"efSearch": config.index_ef_search}}.get(kind, {})
    return {key: value for key, value in wanted.items() if value > 0}


class CandidateRetriever:
    """Queries -> catalog positions over ``spec.representations``.

    A faiss ``ItemIndex`` (``config.index_kind``) answers the searches. When that index is
    exact (``flat``), the same exact nearest neighbours are computed as one chunked torch
    matmul + arg-min instead: on a few cores ``IndexFlatL2`` spends most of a FLAIR update
    on the (B*k, N) search, the matmul is ~4x faster and gives the same neighbours (up to
    exact distance ties).
    """

    def __init__(self, spec: EnvSpec, config: AgentConfig, *, chunk: int = 64) -> None:

        assert spec.representations is not None
        self.num_items = spec.num_items
        self.slate_size = spec.slate_size
        self.chunk = chunk
        self.representations = torch.from_numpy(spec.representations)  # (N, D)
        self.index = ItemCatalog.from_arrays(spec.representations).build_index(
            config.index_kind, **index_params(config, spec.num_items))
        self.exact = self.index.kind == "flat"
        # [q, 1] @ [-2c; |c|^2] = |c|^2 - 2 q.c ranks items like |q - c|^2 (|q|^2 is constant
        # per query): one plain matmul, no broadcast add. The columns are padded to whole
        # blocks of ``_BLOCK`` items with score +inf (never the nearest).
        reps = self.representations
        blocks = -(-self.num_items // _BLOCK)
        augmented = torch.zeros(reps.shape[1] + 1, blocks * _BLOCK)  # (D + 1, N')
        augmented[:-1, : self.num_items] = -2.0 * reps.T
        augmented[-1, : self.num_items] = (reps**2).sum(dim=1)
        augmented[-1, self.num_items :] = float("inf")
        self._augmented = augmented
        # one score buffer reused by every search: a fresh (chunk, N) tensor per call costs
        # more in page faults than the matmul itself
        self._scores = torch.empty(0)
        self._lock = threading.Lock()

    def _search(self, queries: np.ndarray, n: int) -> np.ndarray:
        """``(B, q, D)`` -> ``(B, q, n)`` positions of the n nearest items (L2)."""
        if not self.exact:
            return self.index.search_positions(queries, n)[1].astype(np.int64)
        return self._exact_search(queries, n)

    def recall_at_1(self, queries: np.ndarray, *, limit: int = 1024,
                    seed: int = 0) -> float | None:
        """Share of ``queries (..., D)`` (at most ``limit`` of them, drawn with ``seed``)
        whose nearest item by the index is a nearest item by the exact search (ties
        count: an item as near as the exact one is a hit); None when the index is exact."""
        if self.exact:
            return None
        flat = np.asarray(queries, dtype=np.float32).reshape(-1, queries.shape[-1])
        if len(flat) == 0:
            return None
        if len(flat) > limit:
            flat = flat[np.random.default_rng(seed).choice(len(flat), limit, replace=False)]
        approx = self._search(flat[:, None], 1)[:, 0, 0]  # (Q,)
        exact = self._exact_search(flat[:, None], 1)[:, 0, 0]
        reps = self.representations.numpy().astype(np.float64)
        q = flat.astype(np.float64)

        def distance(positions: np.ndarray) -> np.ndarray:
            safe = np.maximum(positions, 0)
            return np.where(positions >= 0, ((q - reps[safe]) ** 2).sum(axis=1), np.inf)

        nearest = distance(exact)
        return float(np.mean(distance(approx) <= nearest * (1 + 1e-6) + 1e-9))

    def _exact_search(self, queries: np.ndarray, n: int) -> np.ndarray:
        """The exact ``_search``: chunked ``[q, 1] @ [-2c; |c|^2]`` and a blocked arg-min."""
        flat = torch.from_numpy(np.ascontiguousarray(queries, dtype=np.float32)).reshape(
            -1, queries.shape[-1])
        flat = torch.cat([flat, torch.ones(flat.shape[0], 1)], dim=1)  # (B*q, D + 1)
        out = torch.empty(flat.shape[0], n, dtype=torch.int64)
        with torch.no_grad(), self._lock:
            if self._scores.shape[0] < min(self.chunk, flat.shape[0]):
                self._scores = torch.empty(min(self.chunk, flat.shape[0]),
                                           self._augmented.shape[1])
            for start in range(0, flat.shape[0], self.chunk):
                rows = flat[start : start + self.chunk]
                scores = self._scores[: rows.shape[0]]  # (c, N')
                torch.mm(rows, self._augmented, out=scores)
                if n == 1:
                    out[start : start + rows.shape[0], 0] = _first_argmin(scores)
                else:
                    out[start : start + rows.shape[0]] = _smallest(scores, n)
        return out.numpy().reshape(*queries.shape[:-1], n)

    def retrieve(self, queries: np.ndarray, per_query: int = 1) -> np.ndarray:
        """Candidates of the queries ``(B, q, D)`` -> ``(B, q * per_query)`` positions by the
        package's one candidate rule (``flair_rec.candidates``): query j's ``per_query``
        nearest items, distinct across queries for slates (m > 1), one search call."""
        per_query = min(per_query, self.num_items)
        distinct = self.slate_size > 1 and queries.shape[1] > 1
        fetch = candidate_rule.fetch_size(per_query, queries.shape[1], distinct=distinct,
                                          num_items=self.num_items)
        return candidate_rule.candidates(self._search(queries, fetch), per_query=per_query,
                                         distinct=distinct)

    def neighbours(self, queries: np.ndarray, n: int) -> np.ndarray:
        """The n nearest items of each query: ``(B, q, D)`` -> ``(B, q * n)`` positions."""
        positions = self._search(queries, min(n, self.num_items))
        return positions.reshape(queries.shape[0], -1)

    def items(self, positions: np.ndarray | torch.Tensor) -> torch.Tensor:
        """Positions ``(B, n)`` -> representations ``(B, n, D)`` float32."""
        return self.representations[torch.as_tensor(positions, dtype=torch.int64)]


class RetrievalCore:
    """Acting and the selection update for an agent whose actor emits queries.

    ``neighbours_per_query`` = 1: each query maps to its nearest item (FLAIR);
    ``> 1``: each query contributes its n nearest items (Wolpertinger k-NN baselines; in
    continuous envs, the query plus n-1 Gaussian samples around it).
    """

    def __init__(self, spec: EnvSpec, config: AgentConfig, *, rng: np.random.Generator,
                 neighbours_per_query: int = 1) -> None:
        if spec.discrete and config.k < spec.slate_size:
            raise ConfigError(
                f"agent.k={config.k} must be >= the slate size m={spec.slate_size}"
            )
        self.spec = spec
        self.config = config
        self.rng = rng
        self.neighbours_per_query = neighbours_per_query
        self.selection = SelectionLearner(spec, config)
        self.retriever = CandidateRetriever(spec, config) if spec.discrete else None
        low, high = spec.query_bounds()
        self.low, self.high = low, high  # (D,) float32

    # -------------------------------------------------------------- schedules

    def query_noise(self, step: int) -> float:
        c = self.config
        return linear_schedule(c.query_noise_start, c.query_noise_end, c.query_noise_decay, step)

    def epsilon(self, step: int) -> float:
        c = self.config
        return linear_schedule(c.epsilon_start, c.epsilon_end, c.epsilon_decay, step)

    # -------------------------------------------------------------- candidates

    def candidates(self, queries: np.ndarray, *, noise_rng: np.random.Generator | None = None
                   ) -> tuple[np.ndarray | None, np.ndarray]:
        """Queries ``(B, q, D)`` -> (candidate positions ``(B, k)`` or None, candidate
        representations ``(B, k, D)`` as numpy)."""
        n = self.neighbours_per_query
        if self.retriever is not None:
            positions = self.retriever.retrieve(queries, n)
            return positions, self.spec.representations[positions]
        if n == 1:
            return None, queries
        # continuous k-NN baseline: the query and n-1 Gaussian samples around it
        rng = noise_rng or self.rng
        scale = 0.1 * (self.high - self.low)
        samples = queries[:, :, None, :] + rng.normal(
            0.0, 1.0, size=(*queries.shape[:2], n - 1, queries.shape[2])) * scale
        samples = np.clip(samples, self.low, self.high).astype(np.float32)
        stacked = np.concatenate([queries[:, :, None, :], samples], axis=2)
        return None, stacked.reshape(queries.shape[0], -1, queries.shape[2])

    @property
    def bootstraps(self) -> bool:
        """Whether TD targets look at the next state (gamma > 0): with gamma = 0 the target is
        the reward, and neither the target actors nor a next-state retrieval need to run."""
        return self.config.gamma != 0.0

    @torch.no_grad()
    def next_state_target(self, rewards: torch.Tensor, terminated: torch.Tensor,
                          next_state: torch.Tensor, next_queries: torch.Tensor | None
                          ) -> torch.Tensor:
        """TD target ``(B,)`` over the candidates retrieved from ``next_queries (B, q, D)``
        (None allowed when not ``bootstraps``)."""
        if not self.bootstraps:  # a bandit target: no next-state retrieval to pay for
            return rewards.to(torch.float32)
        _, items = self.candidates(next_queries.numpy())
        items_t = torch.as_tensor(items, dtype=torch.float32)
        return self.selection.td_target(rewards, terminated, next_state, items_t)

    @torch.no_grad()
    def td_target(self, batch: Batch, next_state: torch.Tensor,
                  target_queries: Callable[[], torch.Tensor], *, draws: bool = False
                  ) -> torch.Tensor:
        """The TD target ``(B,)`` of ``batch``. ``target_queries()`` gives the target actors'
        queries at ``next_state`` ``(B, q, D)``; it runs only when the target bootstraps, or
        when ``draws`` (it takes random numbers, TD3's target smoothing: later updates
        depend on the generator's state, so it draws as it always did)."""
        next_queries = target_queries() if self.bootstraps or draws else None
        return self.next_state_target(batch.rewards, batch.terminated, next_state,
                                      next_queries)

    def stored_candidates(self, queries: np.ndarray) -> np.ndarray | None:
        """Candidate positions ``(B, k)`` of stored queries ``(B, q, D)``, as acting retrieves
        them: what the replay buffer keeps for transitions the agent did not act on (the
        random warm-up, logged decisions, an older checkpoint). None in continuous envs."""
        positions, _ = self.candidates(np.asarray(queries, dtype=np.float32))
        return positions

    def stored_items(self, queries: torch.Tensor, candidates: torch.Tensor | None
                     ) -> torch.Tensor:
        """Representations ``(B, k, D)`` of the candidates that stored ``queries (B, q, D)``
        retrieved: gathered from the replay buffer's ``candidates (B, k)`` when it keeps
        them, else searched again (the same search of the same queries: the same items)."""
        if candidates is not None:
            return self.retriever.items(candidates)
        _, items = self.candidates(queries.numpy())
        return torch.as_tensor(items)

    def action_items(self, actions: torch.Tensor) -> torch.Tensor:
        """Executed actions of a batch -> representations ``(B, m, D)`` the selection Q scores."""
        if self.retriever is not None:
            return self.retriever.items(actions.reshape(actions.shape[0], -1))
        return actions.reshape(actions.shape[0], 1, -1).to(torch.float32)

    # ------------------------------------------------------------------ acting

    def act_from_queries(self, state: torch.Tensor, queries: np.ndarray, *, explore: bool,
                         step: int, epsilon_mixing: bool = True) -> Decision:
        """Exploration noise, retrieval, scoring and selection for greedy ``queries``.
        ``epsilon_mixing=False``: the query noise is the only exploration (DDPG and TD3,
        whose one query is the action: there is nothing to mix over)."""
        noise = self.query_noise(step) if explore else 0.0
        epsilon = self.epsilon(step) if explore and epsilon_mixing else 0.0
        if noise > 0:
            jitter = self.rng.normal(0.0, 1.0, size=queries.shape) * noise * (self.high - self.low)
            queries = np.clip(queries + jitter, self.low, self.high).astype(np.float32)
        with stage("act/retrieve"):
            positions, items = self.candidates(queries)
        with stage("act/select"), torch.no_grad():
            scores = self.selection.q(state, torch.as_tensor(items, dtype=torch.float32))
        scores_np = scores.numpy().astype(np.float32)  # (B, k)
        batch = scores_np.shape[0]
        if positions is None:  # continuous: candidates are actions
            choice = scores_np.argmax(axis=1)
            if epsilon > 0:
                explore_rows = self.rng.random(batch) < epsilon
                uniform = self.rng.integers(0, scores_np.shape[1], size=batch)
                choice = np.where(explore_rows, uniform, choice)
            actions = items[np.arange(batch), choice].astype(np.float32)  # (B, A)
            return Decision(actions=actions, queries=queries, candidate_ids=None,
                            candidate_scores=scores_np, slate_pscore=None,
                            pscore_item_position=None, epsilon=epsilon, query_noise=noise)
        sample = sample_slates(positions, scores_np, m=self.spec.slate_size, epsilon=epsilon,
                               pool=self.config.exploration_pool,
                               num_items=self.spec.num_items, rng=self.rng)
        exact = noise == 0.0
        return Decision(
            actions=sample.slate,
            queries=queries,
            candidate_ids=positions,
            candidate_scores=scores_np,
            slate_pscore=sample.slate_pscore if exact else None,
            pscore_item_position=sample.pscore_item_position if exact else None,
            epsilon=epsilon,
            query_noise=noise,
        )
