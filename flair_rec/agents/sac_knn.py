"""SAC k-NN: soft actor-critic (Haarnoja et al. 2018, "Soft Actor-Critic Algorithms and
Applications": twin critics, learned temperature) as the retrieval actor of a Wolpertinger
agent.

The actor is a squashed Gaussian policy over *queries*: ``u ~ N(mu(s), sigma(s))``,
``q = centre + half * tanh(u)`` in the query box. The query's k nearest items are the
candidates (continuous envs: the query and k-1 Gaussian samples around it, as DDPG k-NN)
and the selection Q picks among them, as in DDPG k-NN. The actor is trained through a
twin retrieval critic ``Q_ret,1/2(s, q)`` on the query (DDPG2 k-NN's ``RetrievalCritic``,
made soft and twinned):

1. TD target ``y = r + gamma (1-d) max_{a' in A'(s')} Q_sel_targ(s', c_a')`` with ``A'(s')``
   the k nearest items of the *target* policy's mean query at ``s'`` (every retrieval
   agent's selection target); the selection Q regresses it on the executed item(s);
2. both retrieval critics regress the soft target ``y - gamma (1-d) alpha log pi(q'|s')``,
   ``q' ~ pi(.|s')`` the current policy (SAC's entropy bonus of the next state; with
   gamma 0, the RecSim presets, it is ``y``), on the executed (sampled) query stored in the
   replay buffer. They need no target copies: the bootstrap is the selection Q's target;
3. the actor minimises ``alpha log pi(q|s) - min(Q_ret,1, Q_ret,2)(s, q)`` with ``q`` the
   reparameterised sample;
4. the temperature minimises ``-alpha (log pi(q|s) + H_target)`` (learned alpha), with
   ``H_target = sac_target_entropy * D`` (default ``-D``);
5. polyak update of the target policy (it only proposes the TD target's next candidates).

Densities are those of the policy squashed into ``[-1, 1]^D`` (``tanh(u)``, before the
affine map onto the query box), so the target entropy does not depend on the catalog's
representation scale.

Exploration is sampling from the policy (plus the selection layer's ε-mixing, as every
agent); there is no Gaussian query noise (``query_noise_*`` are ignored). The executed item
then depends on a continuous sample through a nearest-neighbour search, whose probability
over items has no closed form: **logged propensities are None** for exploring decisions
(``slate_pscore``, ``pscore_item_position``), as for the other agents' query noise, and the
decision's ``query_noise`` reports the realised spread of the sampled queries around the
mean (RMS, in units of the query range). Greedy decisions (``explore=False``), evaluation
and export use the deterministic mean query ``centre + half * tanh(mu(s))``: exact
propensities (1 for the greedy slate), and ``actor.onnx`` outputs that mean ``(B, 1, D)``;
serving searches ``neighbours_per_query = k`` neighbours of it, as for DDPG k-NN.

The sampling noise (acting and the reparameterised samples of the update) is drawn from the
agent's numpy RNG, which the checkpoint stores: a resumed run continues exactly.
"""

from __future__ import annotations

import copy
import math

import numpy as np
import torch
from torch import nn

from flair_rec.agents.base import AgentBase, flat_state
from flair_rec.agents.ddpg_knn import DDPGKnnAgent
from flair_rec.agents.gradients import adam, clip_and_step, frozen
from flair_rec.agents.retrieval_core import RetrievalCore
from flair_rec.agents.twin import TD3Tricks
from flair_rec.networks import CascadedCritic, StateEncoder, initialize, mlp
from flair_rec.replay import Batch
from flair_rec.spec import (
    EPSILON_OPTIONS,
    OBS_ENCODER_OPTIONS,
    RETRIEVAL_OPTIONS,
    AgentConfig,
    Decision,
    EnvSpec,
)

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
_LOG_2PI = math.log(2.0 * math.pi)


class SquashedGaussianPolicy(nn.Module):
    """``pi(q | s)``: a Gaussian in ``R^D`` squashed by tanh into the query box.

    ``forward(state (B, S)) -> (B, 1, D)``: the deterministic mean query (what acting greedily,
    the TD target's next candidates and ``actor.onnx`` use). ``sample(state, noise)`` with
    standard normal ``noise (B, 1, D)`` -> (queries ``(B, 1, D)``, log-densities ``(B,)``),
    reparameterised (differentiable in the parameters)."""

    def __init__(self, spec: EnvSpec, config: AgentConfig) -> None:
        super().__init__()
        self.dim = spec.action_dim
        self.state_encoder = StateEncoder(spec, config)
        self.net = mlp(self.state_encoder.out_dim, config.actor_hidden, 2 * spec.action_dim)
        low, high = spec.query_bounds()
        low, high = torch.as_tensor(low), torch.as_tensor(high)
        self.register_buffer("box_centre", (high + low) / 2)
        self.register_buffer("box_half", (high - low) / 2)

    def distribution(self, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Pre-squash mean and log-std, each ``(B, D)``."""
        mean, log_std = self.net(self.state_encoder(state)).chunk(2, dim=-1)
        return mean, torch.clamp(log_std, LOG_STD_MIN, LOG_STD_MAX)

    def squash(self, pre: torch.Tensor) -> torch.Tensor:
        """``(B, D)`` pre-squash values -> queries ``(B, 1, D)`` in the box."""
        return (self.box_centre + self.box_half * torch.tanh(pre))[:, None, :]

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        mean, _ = self.distribution(state)
        return self.squash(mean)

    def sample(self, state: torch.Tensor, noise: torch.Tensor
               ) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = self.distribution(state)
        eps = noise.reshape(mean.shape)
        pre = mean + log_std.exp() * eps
        # log N(pre; mean, std) - sum log(1 - tanh(pre)^2), the latter written stably as
        # 2 (log 2 - pre - softplus(-2 pre))
        gaussian = (-0.5 * eps**2 - log_std - 0.5 * _LOG_2PI).sum(dim=-1)
        jacobian = (2.0 * (math.log(2.0) - pre - nn.functional.softplus(-2.0 * pre))).sum(-1)
        return self.squash(pre), gaussian - jacobian


class Temperature(nn.Module):
    """SAC's learned temperature, ``alpha = exp(log_alpha)`` (a module so that it is saved
    as one of the agent's parts)."""

    def __init__(self, initial: float) -> None:
        super().__init__()
        self.log_alpha = nn.Parameter(torch.tensor(math.log(initial), dtype=torch.float32))

    @property
    def alpha(self) -> torch.Tensor:
        return self.log_alpha.exp()


class SoftRetrievalCritic:
    """SAC's actor training for a query policy: twin soft retrieval critics on the query,
    the entropy-regularised actor loss and the learned temperature (the module docstring's
    steps 2-4). The ``actor_training`` part of :class:`SacKnnAgent`."""

    PARTS = ("critic", "critic_optimizer", "temperature", "alpha_optimizer")

    def __init__(self, spec: EnvSpec, config: AgentConfig, *, rng: np.random.Generator) -> None:
        self.config = config
        self.rng = rng
        self.critic = CascadedCritic(spec, config, k=2, summary_dim=0)  # the twin, batched
        initialize(self.critic, config.init, config.init_std)
        self.critic_optimizer = adam(self.critic.parameters(), lr=config.critic_lr)
        self.temperature = Temperature(config.sac_alpha_init)
        self.alpha_optimizer = adam(self.temperature.parameters(), lr=config.actor_lr)
        self.target_entropy = float(config.sac_target_entropy * spec.action_dim)
        self.state_dim = spec.state_dim

    def noise(self, shape: tuple[int, ...]) -> torch.Tensor:
        return torch.from_numpy(self.rng.standard_normal(shape, dtype=np.float32))

    def values(self, state: torch.Tensor, queries: torch.Tensor) -> torch.Tensor:
        """Both critics at ``queries (B, 1, D)`` -> ``(B, 2)``."""
        twin = queries.expand(-1, 2, -1)
        return self.critic(state, twin[:, :, :0], twin)

    def update(self, state: torch.Tensor, batch: Batch, target: torch.Tensor, *,
               actor: SquashedGaussianPolicy, actor_optimizer: torch.optim.Optimizer,
               selection_q: torch.nn.Module, move_actor: bool = True) -> dict[str, float]:
        """Steps 2-4; ``move_actor`` False: step 2 only (the shared k-NN update's delayed
        schedule; sac-knn runs none of TD3's changes, so it is always True here)."""
        assert batch.queries is not None, "SAC k-NN needs the executed queries in the buffer"
        alpha = self.temperature.alpha.detach()
        soft_target = target
        if self.config.gamma > 0:
            next_state = flat_state(batch.next_obs, self.state_dim)
            with torch.no_grad():
                _, next_log_prob = actor.sample(next_state, self.noise((len(state), 1,
                                                                        actor.dim)))
            soft_target = target - self.config.gamma * (1.0 - batch.terminated) * (
                alpha * next_log_prob)
        predicted = self.values(state, batch.queries)  # (B, 2)
        critic_losses = ((predicted - soft_target[:, None]) ** 2).mean(dim=0)  # (2,)
        clip_and_step(self.critic_optimizer, critic_losses.sum(),
                      list(self.critic.parameters()), self.config.grad_clip)
        if not move_actor:
            return {"losses/critic_0": float(critic_losses[0].detach()),
                    "losses/critic_1": float(critic_losses[1].detach()),
                    "charts/critic_mean": float(predicted.detach().mean())}

        with frozen(self.critic):
            queries, log_prob = actor.sample(state, self.noise((len(state), 1, actor.dim)))
            value = self.values(state, queries).min(dim=1).values  # (B,)
            actor_loss = (alpha * log_prob - value).mean()
            clip_and_step(actor_optimizer, actor_loss, list(actor.parameters()),
                          self.config.grad_clip)
        entropy_gap = (log_prob.detach() + self.target_entropy).mean()
        alpha_loss = -self.temperature.alpha * entropy_gap
        clip_and_step(self.alpha_optimizer, alpha_loss, list(self.temperature.parameters()),
                      0.0)
        return {"losses/critic_0": float(critic_losses[0].detach()),
                "losses/critic_1": float(critic_losses[1].detach()),
                "losses/actor_0": float(actor_loss.detach()),
                "losses/alpha": float(alpha_loss.detach()),
                "charts/alpha": float(self.temperature.alpha.detach()),
                "charts/entropy": float(-log_prob.detach().mean()),
                "charts/critic_mean": float(predicted.detach().mean())}


class SacKnnAgent(DDPGKnnAgent):
    """Wolpertinger with a SAC query policy: k nearest items of a sampled (exploring) or
    mean (greedy) query, the selection Q picks. DDPG k-NN's update, state and export, with
    ``SoftRetrievalCritic`` as the actor training."""

    name = "sac-knn"
    # no query_noise_* (its exploration is the policy's sampling) and no agent.td3
    OPTIONS = ("k", "actor_lr", "actor_hidden", "critic_lr", "critic_hidden", "critic_form",
               *EPSILON_OPTIONS, *RETRIEVAL_OPTIONS, *OBS_ENCODER_OPTIONS, "sac_alpha_init",
               "sac_target_entropy")
    actor_training = SoftRetrievalCritic
    td3_tricks = ()  # SAC's own twin critics and entropy; no agent.td3

    def __init__(self, *, spec: EnvSpec, config: AgentConfig, seed: int = 0) -> None:
        AgentBase.__init__(self, spec=spec, config=config, seed=seed,  # not DDPG k-NN's
                           query_shape=(1, spec.action_dim))
        self.neighbours_per_query = config.k
        self.tricks = TD3Tricks(spec, config, self.td3_tricks)
        # exploration is the policy's own sampling: the core adds no Gaussian query noise
        # (the query_noise_* options do not apply to sac-knn: all three are overridden)
        quiet = config.replace(query_noise_start=0.0, query_noise_end=0.0, query_noise_decay=0)
        with torch.random.fork_rng():
            torch.manual_seed(seed)
            self.core = RetrievalCore(spec, quiet, rng=self.rng, neighbours_per_query=config.k)
            self.actor = SquashedGaussianPolicy(spec, config)
            initialize(self.actor, config.init, config.init_std)
            self.training = self.actor_training(spec, config, rng=self.rng)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.actor_optimizer = adam(self.actor.parameters(), lr=config.actor_lr)

    def act(self, obs: np.ndarray, *, explore: bool, step: int = 0) -> Decision:
        state = flat_state(obs, self.spec.state_dim)
        with torch.no_grad():
            mean = self.actor(state)  # (B, 1, D)
            if not explore:
                return self.core.act_from_queries(state, mean.numpy(), explore=False, step=step)
            noise = torch.from_numpy(self.rng.standard_normal(mean.shape, dtype=np.float32))
            queries, _ = self.actor.sample(state, noise)
        decision = self.core.act_from_queries(state, queries.numpy(), explore=True, step=step)
        span = torch.as_tensor(self.core.high - self.core.low)
        spread = float((((queries - mean) / span) ** 2).mean().sqrt())
        # a sampled query's item has no closed-form probability: no propensities
        decision.slate_pscore = None
        decision.pscore_item_position = None
        decision.pscore_cascade = None
        decision.query_noise = spread
        return decision
