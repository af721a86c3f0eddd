"""Networks: shapes, batched members, list encoders, inits, the cascade's consistency."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from flair_rec.errors import ConfigError
from flair_rec.networks import (
    BatchedMLP,
    CascadedActor,
    CascadedCritic,
    SelectionQNetwork,
    StateEncoder,
    initialize,
    make_list_encoder,
    mlp,
)
from flair_rec.spec import AgentConfig, EnvSpec
from flair_rec.utils import polyak_update

ENCODERS = ["deepset", "bilstm", "transformer", "identity"]


def _discrete_spec(n: int = 50, d: int = 6, obs=(5,), m: int = 1, grid: bool = False) -> EnvSpec:
    reps = np.random.default_rng(0).random((n, d), dtype=np.float32)
    return EnvSpec(obs_shape=obs, discrete=True, representations=reps, action_dim=d,
                   slate_size=m, obs_encoder=grid)


def _continuous_spec() -> EnvSpec:
    return EnvSpec(obs_shape=(11,), discrete=False, representations=None, action_dim=5,
                   action_low=(-1.0,) * 5, action_high=(1.0,) * 5)


def test_mlp_and_batched_mlp_members_match():
    torch.manual_seed(0)
    net = mlp(7, (16, 8), 3)
    assert net(torch.randn(4, 7)).shape == (4, 3)
    batched = BatchedMLP(5, 7, (16, 8), 3)
    x = torch.randn(5, 4, 7)
    out = batched(x)
    assert out.shape == (5, 4, 3)
    for i in range(5):  # every member is an independent MLP
        torch.testing.assert_close(batched.forward_member(i, x[i]), out[i])


@pytest.mark.parametrize("kind", ENCODERS)
def test_list_encoders_shapes_and_prefixes(kind):
    torch.manual_seed(0)
    encoder = make_list_encoder(kind, 6, 16)
    items = torch.rand(3, 4, 6)
    summary = encoder(items)
    assert summary.shape == (3, encoder.out_dim)
    assert encoder.out_dim == (0 if kind == "identity" else 16)
    prefixes = encoder.encode_prefixes(items)  # (B, k, E)
    assert prefixes.shape == (3, 4, encoder.out_dim)
    if kind != "identity":
        assert torch.all(prefixes[:, 0] == 0)  # the empty list
        for i in range(1, 4):
            torch.testing.assert_close(prefixes[:, i], encoder(items[:, :i]),
                                       atol=1e-5, rtol=1e-5)
        # the summary depends on the list
        assert not torch.allclose(encoder(items[:, :2]), encoder(items[:, 2:]))


def test_deepset_is_permutation_invariant_and_bilstm_is_not_forced_to_be():
    torch.manual_seed(0)
    items = torch.rand(2, 4, 6)
    deepset = make_list_encoder("deepset", 6, 8)
    torch.testing.assert_close(deepset(items), deepset(items[:, [2, 0, 3, 1]]))
    with pytest.raises(ConfigError, match="list_encoder"):
        make_list_encoder("gru", 6, 8)


@pytest.mark.parametrize("kind", ["xavier", "gaussian", "xavier+gaussian"])
def test_inits(kind):
    torch.manual_seed(0)
    net = mlp(200, (300,), 100)
    initialize(net, kind, std=0.01)
    hidden, output = net[0], net[2]
    assert torch.all(hidden.bias == 0) and torch.all(output.bias == 0)
    xavier_std = math.sqrt(2.0 / (200 + 300))  # std of xavier-uniform
    hidden_std = float(hidden.weight.detach().std())
    output_std = float(output.weight.detach().std())
    if kind == "xavier":
        assert hidden_std == pytest.approx(xavier_std, rel=0.05)
    elif kind == "gaussian":
        assert hidden_std == pytest.approx(0.01, rel=0.05)
        assert output_std == pytest.approx(0.01, rel=0.05)
    else:
        assert hidden_std == pytest.approx(xavier_std, rel=0.05)
        assert output_std == pytest.approx(0.01, rel=0.05)
    batched = BatchedMLP(3, 200, (300,), 100)
    initialize(batched, kind, std=0.01)
    if kind == "gaussian":
        assert float(batched.layers[0].weight.detach().std()) == pytest.approx(0.01, rel=0.05)
    else:
        assert float(batched.layers[0].weight.detach().std()) == pytest.approx(xavier_std, rel=0.05)
    with pytest.raises(ConfigError, match="init"):
        initialize(net, "orthogonal")


def test_state_encoder_identity_and_grid():
    config = AgentConfig(obs_embed_dim=4, obs_hidden=32)
    plain = StateEncoder(_discrete_spec(), config)
    x = torch.rand(3, 5)
    torch.testing.assert_close(plain(x), x)
    assert "offset" in plain.state_dict() and "scale" in plain.state_dict()
    grid = StateEncoder(_discrete_spec(obs=(8, 8, 3), grid=True), config)
    out = grid(torch.rand(3, 192))
    assert out.shape == (3, 32) and grid.out_dim == 32
    # a single cell change changes the features (cells are not pooled away)
    a = torch.zeros(1, 192)
    b = a.clone()
    b[0, 100] = 1.0
    assert not torch.allclose(grid(a), grid(b))


@pytest.mark.parametrize("kind", ENCODERS)
@pytest.mark.parametrize("discrete", [True, False])
def test_cascaded_actor_and_critic(kind, discrete):
    torch.manual_seed(0)
    spec = _discrete_spec() if discrete else _continuous_spec()
    config = AgentConfig(k=3, actor_hidden=(32, 32, 32), critic_hidden=(32,), encoder_dim=16,
                         list_encoder=kind)
    encoder = make_list_encoder(kind, spec.action_dim, 16)
    actor = CascadedActor(spec, config, k=3, encoder=encoder)
    critic = CascadedCritic(spec, config, k=3, summary_dim=encoder.out_dim)
    state = torch.rand(4, spec.state_dim)
    queries = actor(state)
    assert queries.shape == (4, 3, spec.action_dim)
    low, high = spec.query_bounds()
    assert torch.all(queries >= torch.from_numpy(low))
    assert torch.all(queries <= torch.from_numpy(high))
    torch.testing.assert_close(actor(state), queries)  # deterministic
    # the batched actors given the cascade's own prefixes reproduce the cascade
    prefixes = encoder.encode_prefixes(queries)
    torch.testing.assert_close(actor.forward_given_prefixes(state, prefixes), queries,
                               atol=1e-5, rtol=1e-5)
    values = critic(state, prefixes, queries)
    assert values.shape == (4, 3) and torch.isfinite(values).all()
    encoder_ids = {id(p) for p in encoder.parameters()}
    assert all(id(p) not in encoder_ids for p in actor.actor_parameters())
    assert len(actor.actor_parameters()) + len(encoder_ids) == len(list(actor.parameters()))


def test_cascade_conditions_on_the_list():
    """With a list encoder, actor i's query depends on the earlier queries."""
    torch.manual_seed(0)
    spec = _discrete_spec()
    config = AgentConfig(k=2, actor_hidden=(16,), encoder_dim=8)
    encoder = make_list_encoder("deepset", spec.action_dim, 8)
    actor = CascadedActor(spec, config, k=2, encoder=encoder)
    state = torch.rand(2, spec.state_dim)
    prefixes = encoder.encode_prefixes(actor(state))
    moved = prefixes.clone()
    moved[:, 1] += 1.0
    a = actor.forward_given_prefixes(state, prefixes)
    b = actor.forward_given_prefixes(state, moved)
    torch.testing.assert_close(a[:, 0], b[:, 0])
    assert not torch.allclose(a[:, 1], b[:, 1])


@pytest.mark.parametrize("grid", [False, True])
def test_selection_q_forward_and_catalog_scoring(grid):
    torch.manual_seed(0)
    spec = _discrete_spec(n=37, obs=(8, 8, 3) if grid else (5,), grid=grid)
    q = SelectionQNetwork(spec, AgentConfig(selection_hidden=(16, 8), obs_hidden=16))
    state = torch.rand(3, spec.state_dim)
    reps = torch.from_numpy(spec.representations)
    scores = q(state, reps[None].expand(3, -1, -1))
    assert scores.shape == (3, 37)
    torch.testing.assert_close(q.score_catalog(state, reps, chunk=10), scores,
                               atol=1e-5, rtol=1e-5)


def test_polyak_update():
    online, target = torch.nn.Linear(3, 2), torch.nn.Linear(3, 2)
    before = [p.detach().clone() for p in target.parameters()]
    polyak_update(online.parameters(), target.parameters(), 0.1)
    for p, old, new in zip(online.parameters(), before, target.parameters(), strict=True):
        torch.testing.assert_close(new, 0.9 * old + 0.1 * p.detach())
