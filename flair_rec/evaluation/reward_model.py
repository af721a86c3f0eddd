"""The direct-method reward model: ridge regression on (state, item representation) features.

A per-item mean is useless on a recsys log over 10 000 items (most items are logged a
handful of times), so the model shares strength across items through their
representations. It predicts the reward credited to one slate position::

    rhat(s, c, j) = s^T Theta c + a^T s + b^T c + e_j          # e_j: per-position offset

i.e. a linear model on the features ``[vec(P_s s (P_c c)^T), s, c, onehot(j)]`` where ``j`` is
the page slot (the decision's logged ``position`` plus the item's place in its slate), and
``P_s, P_c`` are fixed random projections used only when ``S * D`` exceeds
``max_bilinear`` (so the normal equations stay small). It is fitted by the normal
equations, accumulated batch by batch (:meth:`RidgeRewardModel.partial_fit`), and its
predictions never materialise the feature matrix. Because the model is linear in the
item representation, its mean over any item distribution is its value at the mean
representation (used for epsilon-mixing targets). numpy only.

:class:`CascadeRewardModel` is the per-position model of Cascade-DR: position ``j`` has its
own ridge model of the reward at ``j`` on the state augmented with the mean representation
of the items above it (``slate[:j]``), still linear in the item at ``j``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_FIT_CHUNK = 4096  # decisions per feature chunk while accumulating X^T X


class RidgeRewardModel:
    """Bilinear ridge regression of per-position rewards (see the module docstring)."""

    def __init__(self, *, state_dim: int, item_dim: int, slate_size: int, l2: float = 1e-3,
                 max_bilinear: int = 1024, seed: int = 0):
        self.state_dim, self.item_dim, self.slate_size = state_dim, item_dim, slate_size
        self.l2 = l2
        rng = np.random.default_rng(seed)
        side = int(np.floor(np.sqrt(max_bilinear)))
        self.state_proj = None  # (S, S') or None
        self.item_proj = None   # (D, D') or None
        if state_dim * item_dim > max_bilinear:
            if state_dim > side:
                self.state_proj = (rng.normal(size=(state_dim, side)) / np.sqrt(side))
            if item_dim > side:
                self.item_proj = (rng.normal(size=(item_dim, side)) / np.sqrt(side))
        self.proj_state_dim = state_dim if self.state_proj is None else side
        self.proj_item_dim = item_dim if self.item_proj is None else side
        self.num_features = (self.proj_state_dim * self.proj_item_dim + state_dim + item_dim
                             + slate_size)
        self.xtx = np.zeros((self.num_features, self.num_features))
        self.xty = np.zeros(self.num_features)
        self.count = 0
        self.coef: np.ndarray | None = None  # (F,)

    def _slots(self, slots: np.ndarray | None, batch: int, m: int) -> np.ndarray:
        """Page slot of every item: ``slots`` (B, m), or 0..m-1 when not given."""
        if slots is None:
            return np.broadcast_to(np.arange(m), (batch, m))
        return np.asarray(slots, dtype=np.int64)

    def _features(self, states: np.ndarray, items: np.ndarray,
                  slots: np.ndarray | None = None) -> np.ndarray:
        """states (B, S), items (B, m, D), slots (B, m) -> features (B * m, F) float64."""
        batch, m, _ = items.shape
        s = states.astype(np.float64)
        c = items.astype(np.float64)
        ps = s if self.state_proj is None else s @ self.state_proj          # (B, S')
        pc = c if self.item_proj is None else c @ self.item_proj            # (B, m, D')
        bilinear = (ps[:, None, :, None] * pc[:, :, None, :]).reshape(batch, m, -1)
        onehot = np.eye(self.slate_size)[self._slots(slots, batch, m)]  # (B, m, slots)
        parts = [bilinear, np.broadcast_to(s[:, None, :], (batch, m, s.shape[1])), c, onehot]
        return np.concatenate(parts, axis=2).reshape(batch * m, -1)

    def partial_fit(self, states: np.ndarray, items: np.ndarray, targets: np.ndarray,
                    slots: np.ndarray | None = None) -> None:
        """Accumulate normal equations. states (B, S), items (B, m, D), targets (B, m),
        slots (B, m) the items' page slots (default 0..m-1)."""
        for start in range(0, states.shape[0], _FIT_CHUNK):
            stop = start + _FIT_CHUNK
            x = self._features(states[start:stop], items[start:stop],
                               None if slots is None else slots[start:stop])  # (b*m, F)
            y = np.asarray(targets[start:stop], dtype=np.float64).reshape(-1)
            self.xtx += x.T @ x
            self.xty += x.T @ y
            self.count += x.shape[0]

    def solve(self) -> RidgeRewardModel:
        """Solve ``(X^T X + lambda I) coef = X^T y`` with lambda relative to the mean diagonal."""
        diag_mean = float(np.mean(np.diag(self.xtx))) if self.count else 1.0
        ridge = self.l2 * max(diag_mean, 1e-12)
        self.coef = np.linalg.solve(self.xtx + ridge * np.eye(self.num_features), self.xty)
        return self

    def fit(self, states: np.ndarray, items: np.ndarray, targets: np.ndarray,
            slots: np.ndarray | None = None) -> RidgeRewardModel:
        self.partial_fit(states, items, targets, slots)
        return self.solve()

    def predict(self, states: np.ndarray, items: np.ndarray,
                slots: np.ndarray | None = None) -> np.ndarray:
        """Per-position predictions: states (B, S), items (B, m, D) -> (B, m) float64."""
        assert self.coef is not None, "solve() first"
        coef = self.coef
        sp, dp = self.proj_state_dim, self.proj_item_dim
        theta = coef[: sp * dp].reshape(sp, dp)                              # (S', D')
        offset = sp * dp
        a = coef[offset: offset + self.state_dim]
        b = coef[offset + self.state_dim: offset + self.state_dim + self.item_dim]
        e = coef[offset + self.state_dim + self.item_dim:]
        s = states.astype(np.float64)
        c = items.astype(np.float64)
        ps = s if self.state_proj is None else s @ self.state_proj
        pc = c if self.item_proj is None else c @ self.item_proj
        m = items.shape[1]
        bilinear = np.einsum("bd,bmd->bm", ps @ theta, pc)                   # (B, m)
        return bilinear + (s @ a)[:, None] + c @ b + e[self._slots(slots, len(s), m)]

    def predict_slate(self, states: np.ndarray, items: np.ndarray,
                      slots: np.ndarray | None = None) -> np.ndarray:
        """Predicted decision reward: the sum over positions. -> (B,)."""
        return self.predict(states, items, slots).sum(axis=1)

    def item_table(self, representations: np.ndarray) -> ItemTable:
        """Per-item terms of the model over a catalog, for :meth:`predict_positions`.

        Because ``rhat`` is linear in ``c``, ``s^T Theta' c + b^T c`` (``Theta'`` = the
        bilinear block mapped back through the projections) is ``s . u_c + v_c`` with
        ``u = reps Theta'^T`` (N, S) and ``v = reps b`` (N,): predicting a catalog item
        is then a gather and an S-length dot product, no per-batch matrix products.
        """
        assert self.coef is not None, "solve() first"
        coef = self.coef
        sp, dp = self.proj_state_dim, self.proj_item_dim
        theta = coef[: sp * dp].reshape(sp, dp)                              # (S', D')
        if self.state_proj is not None:
            theta = self.state_proj @ theta                                  # (S, D')
        if self.item_proj is not None:
            theta = theta @ self.item_proj.T                                 # (S, D)
        offset = sp * dp
        a = coef[offset: offset + self.state_dim]
        b = coef[offset + self.state_dim: offset + self.state_dim + self.item_dim]
        e = coef[offset + self.state_dim + self.item_dim:]
        reps = np.asarray(representations, dtype=np.float64)                 # (N, D)
        return ItemTable(u=np.ascontiguousarray(reps @ theta.T), v=reps @ b, a=a, e=e)

    def predict_positions(self, states: np.ndarray, positions: np.ndarray,
                          table: ItemTable, slots: np.ndarray | None = None) -> np.ndarray:
        """Decision reward of the catalog items at ``positions`` (B, m): (B,) float64.

        Equal to ``predict_slate(states, reps[positions])`` (``table`` from
        :meth:`item_table` over ``reps``), without materialising the items.
        """
        s = np.asarray(states, dtype=np.float64)                             # (B, S)
        m = positions.shape[1]
        # sum_j (s . u_{c_j} + a . s): gather-summed item terms, one S-length dot per row.
        u = table.u[positions[:, 0]] if m == 1 else table.u[positions].sum(axis=1)  # (B, S)
        out = np.einsum("bs,bs->b", s, u + m * table.a[None, :])
        out += table.v[positions].sum(axis=1)
        out += float(table.e[:m].sum()) if slots is None else table.e[slots].sum(axis=1)
        return out

    def predict_items(self, states: np.ndarray, table: ItemTable,
                      slot: np.ndarray) -> np.ndarray:
        """Every catalog item's prediction at page slot ``slot`` (B,): (B, N) float64."""
        s = np.asarray(states, dtype=np.float64)                             # (B, S)
        out = s @ table.u.T                                                  # (B, N)
        out += table.v[None, :]
        out += (s @ table.a + table.e[np.asarray(slot, dtype=np.int64)])[:, None]
        return out


@dataclass(frozen=True)
class ItemTable:
    """Per-item terms of a fitted :class:`RidgeRewardModel` (see ``item_table``)."""

    u: np.ndarray  # (N, S) float64: Theta c for each item c, in state space
    v: np.ndarray  # (N,) float64: b . c
    a: np.ndarray  # (S,) float64: state coefficients
    e: np.ndarray  # (m_max,) float64: per-position offsets


class CascadeRewardModel:
    """``qhat_j(s, slate[:j], c)``: one :class:`RidgeRewardModel` per slate position.

    Position j's model sees ``[s, mean_{l<j} c_l]`` as its state (``s`` alone at j = 0) and
    the item at j; it is fitted on that position's credited rewards only. Being linear in
    the item at j, its mean over the target's item distribution at j is its value at the
    mean representation (:meth:`predict` with expected items).
    """

    def __init__(self, *, state_dim: int, item_dim: int, slate_size: int, l2: float = 1e-3,
                 seed: int = 0):
        self.models = [RidgeRewardModel(state_dim=state_dim + (item_dim if j else 0),
                                        item_dim=item_dim, slate_size=1, l2=l2, seed=seed)
                       for j in range(slate_size)]

    @staticmethod
    def _context(states: np.ndarray, prefix_items: np.ndarray, j: int) -> np.ndarray:
        """Position j's model state: (B, S) or (B, S + D)."""
        if j == 0:
            return np.asarray(states, dtype=np.float64)
        return np.concatenate([np.asarray(states, dtype=np.float64),
                               prefix_items[:, :j].astype(np.float64).mean(axis=1)], axis=1)

    def fit(self, states: np.ndarray, items: np.ndarray, targets: np.ndarray,
            lengths: np.ndarray | None = None) -> CascadeRewardModel:
        """states (n, S); items (n, m, D) the logged slates' representations; targets (n, m);
        lengths (n,) each slate's own size when they differ (items beyond it are padding)."""
        for j, model in enumerate(self.models):
            rows = slice(None) if lengths is None else np.flatnonzero(lengths > j)
            model.fit(self._context(states[rows], items[rows], j), items[rows, j:j + 1],
                      targets[rows, j:j + 1])
        return self

    def predict(self, states: np.ndarray, prefix_items: np.ndarray,
                items: np.ndarray) -> np.ndarray:
        """``qhat_j`` at every position: (B, m) float64.

        ``prefix_items`` (B, m, D): the logged slate (its first j items are position j's
        context); ``items`` (B, m, D): the item at each position, or its expectation.
        """
        m = items.shape[1]
        out = np.empty((items.shape[0], m))
        for j, model in enumerate(self.models[:m]):
            out[:, j] = model.predict(self._context(states, prefix_items, j),
                                      items[:, j:j + 1])[:, 0]
        return out
