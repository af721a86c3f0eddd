"""Network building blocks: MLPs, batched MLPs (k members in one op), the state encoder
(MineWorld cell embeddings), list encoders, the cascaded actor and critic, and the
selection Q-network (paper Appendix B).

Every module takes the *flattened* state ``(B, S)`` so that exported graphs have
one input layout for every env; the state encoder reshapes it when it needs the
grid. Constants (query bounds, observation scaling) are ``register_buffer``s so
``state_dict`` and ONNX export carry them.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import torch
from torch import nn

from flair_rec.errors import ConfigError
from flair_rec.spec import AgentConfig, EnvSpec

# --------------------------------------------------------------------------- MLPs


def mlp(
    in_dim: int, hidden: tuple[int, ...], out_dim: int, *, out_act: bool = False
) -> nn.Sequential:
    """Linear-ReLU stack ``in -> hidden... -> out``; the last Linear is tagged as an output
    layer (for the xavier+gaussian init); ReLU after it only when ``out_act``."""
    layers: list[nn.Module] = []
    width = in_dim
    for size in hidden:
        layers += [nn.Linear(width, size), nn.ReLU()]
        width = size
    last = nn.Linear(width, out_dim)
    last.is_output_layer = True  # type: ignore[attr-defined]
    layers.append(last)
    if out_act:
        layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class BatchedLinear(nn.Module):
    """``M`` independent linear layers applied in one batched matmul.

    x ``(M, B, in)`` -> ``(M, B, out)``; ``forward_member(i, x)`` applies member i to
    ``(B, in)``. Used for the k cascaded actors / critics so an update costs one op per
    layer instead of k.
    """

    def __init__(self, members: int, in_dim: int, out_dim: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.empty(members, in_dim, out_dim))
        self.bias = nn.Parameter(torch.zeros(members, 1, out_dim))
        self.is_output_layer = False
        bound = 1.0 / math.sqrt(max(in_dim, 1))
        nn.init.uniform_(self.weight, -bound, bound)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, x, self.weight)

    def forward_member(self, index: int, x: torch.Tensor) -> torch.Tensor:
        return torch.addmm(self.bias[index], x, self.weight[index])  # (B, in) -> (B, out)


def share_members(module: nn.Module) -> None:
    """Make every member of each ``BatchedLinear`` in ``module`` a copy of member 0."""
    with torch.no_grad():
        for layer in module.modules():
            if isinstance(layer, BatchedLinear):
                layer.weight.copy_(layer.weight[:1].expand_as(layer.weight))
                layer.bias.copy_(layer.bias[:1].expand_as(layer.bias))


class BatchedMLP(nn.Module):
    """``M`` MLPs of the same shape evaluated together (ReLU between layers)."""

    def __init__(self, members: int, in_dim: int, hidden: tuple[int, ...], out_dim: int) -> None:
        super().__init__()
        sizes = [in_dim, *hidden, out_dim]
        self.layers = nn.ModuleList(
            BatchedLinear(members, a, b) for a, b in zip(sizes[:-1], sizes[1:], strict=True)
        )
        self.layers[-1].is_output_layer = True
        self.members = members

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (M, B, in) -> (M, B, out)
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i < len(self.layers) - 1:
                x = torch.relu(x)
        return x

    def forward_member(self, index: int, x: torch.Tensor) -> torch.Tensor:  # (B, in) -> (B, out)
        for i, layer in enumerate(self.layers):
            x = layer.forward_member(index, x)
            if i < len(self.layers) - 1:
                x = torch.relu(x)
        return x


def initialize(module: nn.Module, kind: str, std: float = 0.01) -> None:
    """Initialise every Linear / BatchedLinear in ``module``.

    ``xavier``: Xavier-uniform weights, zero biases; ``gaussian``: N(0, std) weights, zero
    biases; ``xavier+gaussian``: Xavier hidden layers and N(0, std) output layers (the DDPG
    convention of small initial outputs). LSTM / attention weights keep torch defaults.
    """
    if kind not in ("xavier", "gaussian", "xavier+gaussian"):
        raise ConfigError(f"agent.init: unknown init {kind!r} (xavier, gaussian, xavier+gaussian)")
    for sub in module.modules():
        if isinstance(sub, nn.Linear | BatchedLinear):
            gaussian = kind == "gaussian" or (
                kind == "xavier+gaussian" and getattr(sub, "is_output_layer", False)
            )
            with torch.no_grad():
                if gaussian:
                    sub.weight.normal_(0.0, std)
                elif isinstance(sub, BatchedLinear):
                    fan_in, fan_out = sub.weight.shape[1], sub.weight.shape[2]
                    bound = math.sqrt(6.0 / (fan_in + fan_out))
                    sub.weight.uniform_(-bound, bound)
                else:
                    nn.init.xavier_uniform_(sub.weight)
                if sub.bias is not None:
                    sub.bias.zero_()


# ------------------------------------------------------------------ state encoder


class StateEncoder(nn.Module):
    """Flat state ``(B, S)`` -> features ``(B, F)``.

    Default: affine scaling by buffers (identity unless set) -- a do-nothing encoder.
    With ``spec.obs_encoder`` (MineWorld, obs ``(H, W, C)``): each cell's C values are
    embedded by a 2-layer MLP into ``obs_embed_dim``, the grid is flattened and mapped to
    ``obs_hidden`` features by a Linear + ReLU.
    """

    def __init__(self, spec: EnvSpec, config: AgentConfig) -> None:
        super().__init__()
        self.obs_shape = tuple(spec.obs_shape)
        state_dim = spec.state_dim
        self.register_buffer("offset", torch.zeros(state_dim))
        self.register_buffer("scale", torch.ones(state_dim))
        self.use_grid = bool(spec.obs_encoder)
        if self.use_grid:
            if len(self.obs_shape) < 2:
                raise ConfigError(
                    f"obs_encoder needs a grid observation (H, W, C), got {self.obs_shape}"
                )
            cells = int(np.prod(self.obs_shape[:-1]))
            channels = self.obs_shape[-1]
            self.cell_embed = mlp(channels, (config.obs_embed_dim,), config.obs_embed_dim,
                                  out_act=True)
            self.project = nn.Sequential(
                nn.Linear(cells * config.obs_embed_dim, config.obs_hidden), nn.ReLU()
            )
            self.out_dim = config.obs_hidden
        else:
            self.out_dim = state_dim

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        x = (state - self.offset) * self.scale  # (B, S)
        if not self.use_grid:
            return x
        channels = self.obs_shape[-1]
        cells = x.reshape(x.shape[0], -1, channels)  # (B, H*W, C)
        embedded = self.cell_embed(cells)  # (B, H*W, e)
        return self.project(embedded.flatten(1))  # (B, obs_hidden)


# ------------------------------------------------------------------- list encoders


class ListEncoder(nn.Module):
    """Summarises a list of representations ``(B, L, D)``, L >= 1, into ``(B, out_dim)``.

    ``encode_prefixes(queries (B, k, D)) -> (B, k, out_dim)`` gives, at column i, the
    summary of the prefix ``q_<i`` (column 0: the empty list, encoded as zeros).
    """

    out_dim: int

    def encode_prefixes(self, queries: torch.Tensor) -> torch.Tensor:
        k = queries.shape[1]
        empty = torch.zeros_like(queries[:, 0, :1]).expand(-1, self.out_dim)  # (B, E)
        columns = [empty] + [self(queries[:, :i]) for i in range(1, k)]
        return torch.stack(columns, dim=1)


class IdentityListEncoder(ListEncoder):
    """No list input (FLAIR w/o cascading): a zero-width summary."""

    def __init__(self, dim: int, width: int) -> None:
        super().__init__()
        self.out_dim = 0

    def forward(self, items: torch.Tensor) -> torch.Tensor:
        return items[:, 0, :0]  # (B, 0)

    def encode_prefixes(self, queries: torch.Tensor) -> torch.Tensor:
        return queries[:, :, :0]  # (B, k, 0)


class DeepSetEncoder(ListEncoder):
    """phi (2-layer MLP, ReLU) per element, mean pool, rho (2-layer MLP)."""

    def __init__(self, dim: int, width: int) -> None:
        super().__init__()
        self.phi = mlp(dim, (width,), width, out_act=True)
        self.rho = mlp(width, (width,), width)
        self.out_dim = width

    def forward(self, items: torch.Tensor) -> torch.Tensor:
        return self.rho(self.phi(items).mean(dim=1))

    def encode_prefixes(self, queries: torch.Tensor) -> torch.Tensor:
        # all k prefix means from one phi pass: cumulative sums / lengths
        k = queries.shape[1]
        features = self.phi(queries)  # (B, k, W)
        empty = torch.zeros_like(features[:, :1])  # (B, 1, W): summary of the empty list
        if k == 1:
            return empty
        sums = torch.cumsum(features, dim=1)[:, : k - 1]  # prefix sums of lengths 1..k-1
        lengths = torch.arange(1, k, dtype=features.dtype, device=features.device)
        encoded = self.rho(sums / lengths[None, :, None])  # (B, k-1, E)
        return torch.cat([empty, encoded], dim=1)


class BiLSTMEncoder(ListEncoder):
    """phi (2-layer MLP), 2-layer bidirectional LSTM, final states of both directions, rho."""

    def __init__(self, dim: int, width: int) -> None:
        super().__init__()
        half = max(1, width // 2)
        self.phi = mlp(dim, (width,), width, out_act=True)
        self.lstm = nn.LSTM(width, half, num_layers=2, bidirectional=True, batch_first=True)
        self.rho = mlp(2 * half, (width,), width)
        self.out_dim = width

    def forward(self, items: torch.Tensor) -> torch.Tensor:
        _, (hidden, _) = self.lstm(self.phi(items))  # hidden (layers*2, B, half)
        return self.rho(torch.cat([hidden[-2], hidden[-1]], dim=-1))


class TransformerEncoder(ListEncoder):
    """phi (2-layer MLP), one self-attention + feed-forward block (residual, layer norm),
    mean pool, Linear. Attention is written out so it exports to ONNX as plain ops."""

    def __init__(self, dim: int, width: int, heads: int = 4) -> None:
        super().__init__()
        while width % heads:
            heads -= 1
        self.heads = heads
        self.phi = mlp(dim, (width,), width, out_act=True)
        self.qkv = nn.Linear(width, 3 * width)
        self.attn_out = nn.Linear(width, width)
        self.norm1 = nn.LayerNorm(width)
        self.ff = mlp(width, (2 * width,), width)
        self.norm2 = nn.LayerNorm(width)
        self.out = nn.Linear(width, width)
        self.out.is_output_layer = True  # type: ignore[attr-defined]
        self.out_dim = width

    def forward(self, items: torch.Tensor) -> torch.Tensor:
        x = self.phi(items)  # (B, L, W)
        batch, length, width = x.shape
        head_dim = width // self.heads
        q, k, v = self.qkv(x).chunk(3, dim=-1)

        def split(t: torch.Tensor) -> torch.Tensor:  # (B, L, W) -> (B, h, L, W/h)
            return t.reshape(batch, length, self.heads, head_dim).transpose(1, 2)

        weights = torch.softmax(split(q) @ split(k).transpose(-1, -2) / math.sqrt(head_dim), -1)
        attended = (weights @ split(v)).transpose(1, 2).reshape(batch, length, width)
        x = self.norm1(x + self.attn_out(attended))
        x = self.norm2(x + self.ff(x))
        return self.out(x.mean(dim=1))


_ENCODERS: dict[str, type[ListEncoder]] = {
    "deepset": DeepSetEncoder,
    "bilstm": BiLSTMEncoder,
    "transformer": TransformerEncoder,
    "identity": IdentityListEncoder,
}


def make_list_encoder(kind: str, dim: int, width: int) -> ListEncoder:
    """Build the list encoder named by ``AgentConfig.list_encoder``."""
    if kind not in _ENCODERS:
        raise ConfigError(f"agent.list_encoder: unknown encoder {kind!r} ({', '.join(_ENCODERS)})")
    return _ENCODERS[kind](dim, width)


# ------------------------------------------------------------ actors and critics


class QuerySquash(nn.Module):
    """Maps raw actor outputs into the query box: sigmoid onto ``[low, high]`` (discrete
    representation range) or tanh around the box centre (continuous actions)."""

    def __init__(self, low: np.ndarray, high: np.ndarray, *, tanh: bool) -> None:
        super().__init__()
        self.register_buffer("low", torch.as_tensor(low, dtype=torch.float32))
        self.register_buffer("high", torch.as_tensor(high, dtype=torch.float32))
        self.tanh = tanh

    def forward(self, raw: torch.Tensor) -> torch.Tensor:
        if self.tanh:
            centre, half = (self.high + self.low) / 2, (self.high - self.low) / 2
            return centre + half * torch.tanh(raw)
        return self.low + (self.high - self.low) * torch.sigmoid(raw)


class CascadedActor(nn.Module):
    """k actors; actor i maps ``(s, E(q_<i))`` to ``q_i`` (4-layer MLPs by default).

    ``forward(state (B, S)) -> queries (B, k, D)``, deterministic: this is what
    ``actor.onnx`` holds (state encoder, every actor and the list encoder inside).
    With k = 1 and the identity encoder it is a plain DDPG actor.
    """

    def __init__(self, spec: EnvSpec, config: AgentConfig, *, k: int,
                 encoder: ListEncoder) -> None:
        super().__init__()
        self.k = k
        self.state_encoder = StateEncoder(spec, config)
        self.encoder = encoder
        in_dim = self.state_encoder.out_dim + encoder.out_dim
        self.actors = BatchedMLP(k, in_dim, config.actor_hidden, spec.action_dim)
        low, high = spec.query_bounds()
        self.squash = QuerySquash(low, high, tanh=not spec.discrete)

    def forward(self, state: torch.Tensor) -> torch.Tensor:  # (B, S) -> (B, k, D)
        features = self.state_encoder(state)  # (B, F)
        queries: list[torch.Tensor] = []
        for i in range(self.k):
            if i == 0:
                summary = torch.zeros_like(features[:, :1]).expand(-1, self.encoder.out_dim)
            else:
                summary = self.encoder(torch.stack(queries, dim=1))  # (B, E)
            raw = self.actors.forward_member(i, torch.cat([features, summary], dim=-1))
            queries.append(self.squash(raw))
        return torch.stack(queries, dim=1)

    def forward_given_prefixes(self, state: torch.Tensor, summaries: torch.Tensor
                               ) -> torch.Tensor:
        """All k actors at once given prefix summaries ``(B, k, E)`` -> ``(B, k, D)``."""
        features = self.state_encoder(state)  # (B, F)
        k = summaries.shape[1]
        inputs = torch.cat([features[None].expand(k, -1, -1), summaries.transpose(0, 1)], -1)
        return self.squash(self.actors(inputs)).transpose(0, 1)  # (B, k, D)

    def cascade_detached_prefixes(self, state: torch.Tensor
                                  ) -> tuple[torch.Tensor, torch.Tensor]:
        """The cascade with gradients into each actor's own query only (the actor loss).

        ``q_i = actor_i(s, E(q_<i))`` with the prefix summary ``E(q_<i)`` computed without
        gradient from the detached earlier queries: the same values as ``forward`` and the
        same gradients as ``forward_given_prefixes(state, encode_prefixes(forward(state)))``
        in one pass instead of two. -> queries ``(B, k, D)``, summaries ``(B, k, E)``.
        """
        features = self.state_encoder(state)  # (B, F)
        # member views of the batched weights: one stack in backward instead of k selects
        weights = [layer.weight.unbind(0) for layer in self.actors.layers]
        biases = [layer.bias.unbind(0) for layer in self.actors.layers]
        last = len(weights) - 1
        queries: list[torch.Tensor] = []
        summaries: list[torch.Tensor] = []
        for i in range(self.k):
            with torch.no_grad():
                if i == 0:
                    summary = features.new_zeros(features.shape[0], self.encoder.out_dim)
                else:
                    summary = self.encoder(torch.stack(queries, dim=1).detach())  # (B, E)
            summaries.append(summary)
            x = torch.cat([features, summary], dim=-1)
            for layer, (w, b) in enumerate(zip(weights, biases, strict=True)):
                x = torch.addmm(b[i], x, w[i])
                if layer < last:
                    x = torch.relu(x)
            queries.append(self.squash(x))
        return torch.stack(queries, dim=1), torch.stack(summaries, dim=1)

    def actor_parameters(self) -> list[nn.Parameter]:
        """Parameters trained by the actor loss (everything but the shared list encoder)."""
        encoder_ids = {id(p) for p in self.encoder.parameters()}
        return [p for p in self.parameters() if id(p) not in encoder_ids]


class CascadedCritic(nn.Module):
    """k critics; critic i scores ``(s, E(q_<i), q_i)``, all k in one batched op:
    ``forward(state (B, S), summaries (B, k, E), queries (B, k, D)) -> (B, k)``.

    ``config.critic_form``: ``mlp`` (the paper's 2-layer MLP on the concatenation) or
    ``two-tower`` (``<phi_i(s, E), psi_i(q)> + b_i(s, E) + b_i(q)``, see ``TwoTowerScore``).
    """

    def __init__(self, spec: EnvSpec, config: AgentConfig, *, k: int, summary_dim: int) -> None:
        super().__init__()
        self.state_encoder = StateEncoder(spec, config)
        context_dim = self.state_encoder.out_dim + summary_dim
        self.two_tower = config.critic_form == "two-tower"
        if self.two_tower:
            width = config.tower_dim + 1
            self.context_tower = BatchedMLP(k, context_dim, config.tower_state_hidden, width)
            self.query_tower = BatchedMLP(k, spec.action_dim, config.critic_hidden, width)
        else:
            self.critics = BatchedMLP(k, context_dim + spec.action_dim, config.critic_hidden, 1)

    def forward(self, state: torch.Tensor, summaries: torch.Tensor, queries: torch.Tensor
                ) -> torch.Tensor:
        features = self.state_encoder(state)  # (B, F)
        k = queries.shape[1]
        context = torch.cat([features[None].expand(k, -1, -1), summaries.transpose(0, 1)],
                            dim=-1)  # (k, B, F + E)
        if self.two_tower:
            left = self.context_tower(context)  # (k, B, T + 1)
            right = self.query_tower(queries.transpose(0, 1))  # (k, B, T + 1)
            return tower_product(left, right).transpose(0, 1)  # (B, k)
        inputs = torch.cat([context, queries.transpose(0, 1)], dim=-1)  # (k, B, F + E + D)
        return self.critics(inputs).squeeze(-1).transpose(0, 1)  # (B, k)


def tower_product(left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
    """Two-tower score of ``(..., T + 1)`` outputs: the inner product of the first T
    coordinates plus the last coordinate of each side (a context bias and an item bias)."""
    return (left[..., :-1] * right[..., :-1]).sum(-1) + left[..., -1] + right[..., -1]


# ----------------------------------------------------------------- selection Q


class SelectionQNetwork(nn.Module):
    """``Q_sel(s, c)``: ``forward(state (B, S), items (B, n, D)) -> scores (B, n)``.

    ``config.selection_form``:

    * ``mlp``: an MLP over ``concat(state features, item representation)`` (Appendix B.4);
    * ``two-tower``: ``<phi(s), psi(c)> + b(s) + b(c)``, a state tower (``tower_state_hidden``,
      linear by default) and an item tower (``selection_hidden``), each with ``tower_dim + 1``
      outputs. A user's response in RecSim is an interaction of interest and item features;
      the factored form learns it from far fewer updates than an MLP on the concatenation
      (docs/results/learning-notes.md "RecSim-10k"), and it scores a whole catalog with one matrix
      product.

    ``score_catalog`` scores all N items for each state: one matmul (two-tower) or, for the
    MLP, in chunks with the first layer split into a state part and an item part.
    """

    def __init__(self, spec: EnvSpec, config: AgentConfig) -> None:
        super().__init__()
        self.state_encoder = StateEncoder(spec, config)
        self.two_tower = config.selection_form == "two-tower"
        if self.two_tower:
            width = config.tower_dim + 1
            self.state_tower = mlp(self.state_encoder.out_dim, config.tower_state_hidden, width)
            self.item_tower = mlp(spec.action_dim, config.selection_hidden, width)
            # a linear path around the item tower's hidden layers (tower_skip)
            self.item_skip = (nn.Linear(spec.action_dim, width, bias=False)
                              if config.tower_skip else None)
        else:
            self.q = mlp(self.state_encoder.out_dim + spec.action_dim, config.selection_hidden,
                         1)

    def forward(self, state: torch.Tensor, items: torch.Tensor) -> torch.Tensor:
        features = self.state_encoder(state)  # (B, F)
        if self.two_tower:
            left = self.state_tower(features)[:, None, :]  # (B, 1, T + 1)
            return tower_product(left, self.item_embeddings(items))  # (B, n)
        n = items.shape[1]
        inputs = torch.cat([features[:, None].expand(-1, n, -1), items], dim=-1)
        return self.q(inputs).squeeze(-1)  # (B, n)

    def item_embeddings(self, representations: torch.Tensor) -> torch.Tensor:
        """Two-tower: the item tower's outputs ``(..., T + 1)`` (cache them per update)."""
        embedded = self.item_tower(representations)
        if self.item_skip is not None:
            embedded = embedded + self.item_skip(representations)
        return embedded

    def score_embedded(self, state: torch.Tensor, embedded: torch.Tensor) -> torch.Tensor:
        """Two-tower: scores ``(B, N)`` of items whose ``item_embeddings`` are ``embedded``."""
        left = self.state_tower(self.state_encoder(state))  # (B, T + 1)
        return torch.addmm(left[:, -1:] + embedded[None, :, -1], left[:, :-1],
                           embedded[:, :-1].T)

    def score_catalog(self, state: torch.Tensor, representations: torch.Tensor,
                      chunk: int = 65_536, *, cache_floats: int = 1 << 18) -> torch.Tensor:
        """``(B, S)``, ``(N, D)`` -> ``(B, N)`` without materialising ``(B, N, F + D)``.

        ``chunk`` bounds the items per step; steps are further cut so each ``(B, n, H)``
        hidden block holds at most ``cache_floats`` floats (1 MiB: it stays in cache; a
        whole-catalog block of 10k items x 256 states was 655 MB of page faults)."""
        return self.catalog_scorer(representations, chunk=chunk,
                                   cache_floats=cache_floats)(state)

    def catalog_scorer(self, representations: torch.Tensor, chunk: int = 65_536, *,
                       cache_floats: int = 1 << 18) -> Callable[[torch.Tensor], torch.Tensor]:
        """``score_catalog`` of fixed ``representations (N, D)`` as a function of the states,
        with the catalog's side (the item tower, or the MLP's first-layer item part)
        computed once: for scoring one catalog at many states with unchanged weights (an
        evaluation's diagnostics)."""
        if self.two_tower:
            embedded = self.item_embeddings(representations)  # (N, T + 1)
            return lambda state: self.score_embedded(state, embedded)
        first: nn.Linear = self.q[0]
        f_dim = self.state_encoder.out_dim
        item_part_all = representations @ first.weight[:, f_dim:].T  # (N, H)
        rest = self.q[1:]

        def score(state: torch.Tensor) -> torch.Tensor:
            features = self.state_encoder(state)  # (B, F)
            state_part = features @ first.weight[:, :f_dim].T + first.bias  # (B, H)
            step = max(1, min(chunk, cache_floats // max(1, state_part.numel())))
            outputs = []
            for start in range(0, representations.shape[0], step):
                item_part = item_part_all[start : start + step]  # (n, H)
                hidden = state_part[:, None, :] + item_part[None]  # (B, n, H)
                outputs.append(rest(hidden).squeeze(-1))
            return torch.cat(outputs, dim=1)

        return score
