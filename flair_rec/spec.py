"""The agent interface: ``Decision``, ``EnvSpec``, ``AgentConfig`` and the ``Agent`` protocol.

Every agent in ``flair_rec.agents`` takes an ``EnvSpec`` (what the environment
looks like), an ``AgentConfig`` (hyper-parameters, Table 1 defaults for RecSim)
and a seed, and offers the same small interface to the training loop, to export
and to rollout code:

* ``act(obs, explore=..., step=...) -> Decision``: queries, candidates, scores,
  the executed actions and (when they are computable) their propensities;
* ``update(batch) -> dict[str, float]``: one gradient step of every network,
  metrics with namespaced keys (``losses/selection``, ``losses/critic_0``...);
* ``state_dict()`` / ``load_state_dict()``: everything needed to resume,
  target networks, optimisers and the exploration RNG included;
* ``retrieval_module()`` / ``selection_module()``: the torch modules export
  turns into ``actor.onnx`` / ``selection.onnx``.

This module does not import torch so that the training loop and the CLI can
read specs and configs cheaply; the agents themselves do.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np

from flair_rec.errors import ConfigError

if TYPE_CHECKING:  # pragma: no cover
    import torch

    from flair_rec.replay import Batch


@dataclass
class Decision:
    """What an agent decided for a batch of B observations."""

    actions: np.ndarray
    """Executed actions: discrete ``(B, m)`` int64 catalog positions; continuous ``(B, A)``
    float32."""
    queries: np.ndarray | None
    """``(B, q, D)`` float32 retrieval queries after exploration noise (q = k for FLAIR,
    1 for the k-NN baselines); ``None`` for agents without retrieval (DQN oracle). This is
    what the replay buffer stores in ``queries``."""
    candidate_ids: np.ndarray | None
    """``(B, k)`` int64 catalog positions of the retrieved candidates (discrete envs)."""
    candidate_scores: np.ndarray | None
    """``(B, k)`` float32 selection-Q score of each candidate."""
    slate_pscore: np.ndarray | None
    """``(B,)`` float64 probability of the whole slate under the acting policy; ``None``
    when query noise was used (no computable marginal) and in continuous envs."""
    pscore_item_position: np.ndarray | None
    """``(B, m)`` float64 marginal probability of each slate item at its position."""
    pscore_cascade: np.ndarray | None = None
    """``(B, m)`` float64 probability of each prefix ``slate[:j+1]`` (its last column is
    ``slate_pscore``; the decision log's ``pscore_cascade``); ``None`` where
    ``slate_pscore`` is."""
    epsilon: float = 0.0
    """ε of the ε-mixing used for this decision (0 when greedy)."""
    query_noise: float = 0.0
    """Standard deviation of the Gaussian query noise used (0 when none)."""


@dataclass(frozen=True, eq=False)
class EnvSpec:
    """The shape of an environment as the agents see it (built by the training loop)."""

    obs_shape: tuple[int, ...]
    """Observation shape of one env, e.g. ``(30,)`` RecSim, ``(8, 8, 3)`` MineWorld."""
    discrete: bool
    """True when actions are catalog positions (RecSim, MineWorld)."""
    representations: np.ndarray | None
    """``(N, D)`` float32 action representations of a discrete env; ``None`` if continuous."""
    action_dim: int
    """D: representation dimension (discrete) or continuous action dimension."""
    slate_size: int = 1
    """m: items per executed action (1 = the paper's setting)."""
    obs_encoder: bool = False
    """Embed grid cells before the MLPs (MineWorld; Table 1 "obs encoder applied")."""
    action_low: tuple[float, ...] | None = None
    """Lower bound of a continuous action (Box.low); ``None`` for discrete envs."""
    action_high: tuple[float, ...] | None = None
    """Upper bound of a continuous action (Box.high); ``None`` for discrete envs."""

    def __post_init__(self) -> None:
        if self.discrete:
            if self.representations is None:
                raise ConfigError("EnvSpec: a discrete env needs representations (N, D)")
            reps = np.ascontiguousarray(self.representations, dtype=np.float32)
            if reps.ndim != 2 or reps.shape[1] != self.action_dim:
                raise ConfigError(
                    f"EnvSpec: representations shape {reps.shape} does not match "
                    f"action_dim={self.action_dim}"
                )
            if not np.isfinite(reps).all():
                raise ConfigError("EnvSpec: representations contain NaN or inf")
            object.__setattr__(self, "representations", reps)
            if not 1 <= self.slate_size <= reps.shape[0]:
                raise ConfigError(
                    f"EnvSpec: slate_size={self.slate_size} must be in 1..{reps.shape[0]}"
                )
        else:
            if self.slate_size != 1:
                raise ConfigError("EnvSpec: continuous envs have slate_size 1")
            low = self.action_low or (-1.0,) * self.action_dim
            high = self.action_high or (1.0,) * self.action_dim
            if len(low) != self.action_dim or len(high) != self.action_dim:
                raise ConfigError(
                    f"EnvSpec: action bounds have {len(low)}/{len(high)} values, "
                    f"expected action_dim={self.action_dim}"
                )
            object.__setattr__(self, "action_low", tuple(float(v) for v in low))
            object.__setattr__(self, "action_high", tuple(float(v) for v in high))

    @classmethod
    def from_env(cls, env: Any) -> EnvSpec:
        """Build the spec from a gymnasium env (a single env or a ``VectorEnv``)."""
        import gymnasium as gym

        obs_space = getattr(env, "single_observation_space", env.observation_space)
        act_space = getattr(env, "single_action_space", env.action_space)
        unwrapped = getattr(env, "unwrapped", env)
        obs_shape = tuple(int(v) for v in obs_space.shape)
        if isinstance(act_space, gym.spaces.Box):
            return cls(
                obs_shape=obs_shape,
                discrete=False,
                representations=None,
                action_dim=int(np.prod(act_space.shape)),
                obs_encoder=bool(getattr(unwrapped, "obs_encoder", len(obs_shape) == 3)),
                action_low=tuple(np.asarray(act_space.low, dtype=np.float64).ravel().tolist()),
                action_high=tuple(np.asarray(act_space.high, dtype=np.float64).ravel().tolist()),
            )
        reps = getattr(unwrapped, "action_representations", None)
        if reps is None and hasattr(env, "get_attr"):
            reps = env.get_attr("action_representations")[0]
        if reps is None:
            raise ConfigError(
                f"{type(unwrapped).__name__}: discrete env has no action_representations"
            )
        reps = np.asarray(reps, dtype=np.float32)
        if isinstance(act_space, gym.spaces.Discrete):
            slate_size = 1
        elif isinstance(act_space, gym.spaces.MultiDiscrete):
            slate_size = int(np.prod(act_space.shape))
        else:
            raise ConfigError(f"unsupported action space {act_space!r}")
        return cls(
            obs_shape=obs_shape,
            discrete=True,
            representations=reps,
            action_dim=int(reps.shape[1]),
            slate_size=slate_size,
            obs_encoder=bool(getattr(unwrapped, "obs_encoder", len(obs_shape) == 3)),
        )

    @property
    def state_dim(self) -> int:
        """S: flattened observation size (what exported modules take)."""
        return int(np.prod(self.obs_shape))

    @property
    def num_items(self) -> int:
        """N: catalog size (0 for continuous envs)."""
        return 0 if self.representations is None else int(self.representations.shape[0])

    @property
    def action_shape(self) -> tuple[int, ...]:
        """Shape of one stored action: ``(m,)`` positions or ``(A,)`` continuous."""
        return (self.slate_size,) if self.discrete else (self.action_dim,)

    @property
    def action_dtype(self) -> np.dtype:
        """dtype of a stored action: int64 positions or float32 continuous actions."""
        return np.dtype(np.int64) if self.discrete else np.dtype(np.float32)

    def query_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-dimension ``(low, high)`` of the query space: the range of the representations
        (discrete) or the action box (continuous); queries are squashed and clipped into it."""
        if self.discrete:
            assert self.representations is not None
            low = self.representations.min(axis=0)
            high = self.representations.max(axis=0)
            high = np.where(high - low < 1e-6, low + 1e-6, high)
            return low.astype(np.float32), high.astype(np.float32)
        return (
            np.asarray(self.action_low, dtype=np.float32),
            np.asarray(self.action_high, dtype=np.float32),
        )


@dataclass(frozen=True)
class AgentConfig:
    """Agent hyper-parameters; defaults are Table 1 of the paper for RecSim."""

    k: int = 4
    """Candidate list length: number of retrieved candidates per decision (FLAIR and SAVO:
    also the number of cascaded / successive actors, one candidate each)."""
    gamma: float = 0.99
    """Discount factor of every TD target."""
    tau: float = 0.005
    """Polyak factor of the target networks (target <- tau*online + (1-tau)*target)."""
    batch_size: int = 256
    """Transitions per gradient update (the training loop samples this many)."""
    lr: float = 1e-3
    """Adam learning rate of the selection Q-network."""
    actor_lr: float = 1e-4
    """Adam learning rate of the retrieval actors (Table 1 "WOLP actor lr")."""
    critic_lr: float = 1e-3
    """Adam learning rate of the retrieval critics and the list encoder ("WOLP critic lr")."""
    selection_hidden: tuple[int, ...] = (64, 32)
    """Hidden sizes of the selection Q MLP (Table 1 "Q-network hidden dimension")."""
    actor_hidden: tuple[int, ...] = (128, 128, 128)
    """Hidden sizes of each cascaded actor MLP (3 hidden = the paper's 4-layer MLP; the paper
    gives no width). 128: the k cascaded actors are the serving path's largest cost, and at
    3x256 their 2.6 MB of weights no longer fit a core's L2 next to the ANN search (1M-item
    recommend p50 0.47 ms against 0.32 ms at 3x128; benchmarks/RESULTS.md "Serving")."""
    critic_hidden: tuple[int, ...] = (256,)
    """Hidden sizes of each cascaded critic MLP (1 hidden = the paper's 2-layer MLP)."""
    selection_form: str = "mlp"
    """Selection Q: mlp (an MLP on [state, item], the paper) | two-tower (state tower . item
    tower + biases; scores a catalog with one matrix product)."""
    selection_link: str = "identity"
    """Selection Q: what its output is. identity: the value itself, fitted by squared error
    (the paper) | logistic: the logit of the reward, fitted by binary cross-entropy; needs
    gamma = 0 and rewards in [0, 1] (clicks). A RecSim user clicks with probability
    ``sigmoid(<u, f> - no_click_mass)``: a two-tower logit represents that exactly, while a
    two-tower fit of the probability is flat wherever it is near 0 and ranks the few good
    items of a state poorly. Scores rank by the logit (the same order as the probability)."""
    critic_form: str = "mlp"
    """Retrieval critics: mlp (an MLP on [state, list summary, query], the paper) | two-tower
    ([state, summary] tower . query tower + biases: the query gradient depends on the state)."""
    critic_target: str = "td"
    """FLAIR, discrete envs: what critic i regresses on the stored list: td (the executed
    action's TD target, the paper) | selection (max over the list's first i+1 candidates of
    the target selection Q: the list's own value, independent of ε-explored actions)."""
    tower_dim: int = 32
    """Two-tower forms: width of the inner product."""
    tower_skip: bool = False
    """Two-tower selection Q: add a linear map of the item's representation to the item
    tower's output, a path around its hidden ReLU layers. When the user's response is linear
    in the representation (``complexity = "identity"``, or a catalog embedded by a dot-product
    retrieval model) the tower's ReLU layers only approximate that map, and the error
    mis-ranks the few best items of a state; the skip represents it exactly."""
    tower_state_hidden: tuple[int, ...] = ()
    """Two-tower forms: hidden sizes of the state (critics: state + list summary) tower;
    () = linear, ``u^T W psi(c)``: on RecSim it ranked items best from the fewest updates."""
    list_encoder: str = "deepset"
    """List encoder shared by actors and critics: deepset | bilstm | transformer | identity
    (identity = FLAIR w/o cascading: no list input)."""
    encoder_dim: int = 64
    """Width of the list encoder's hidden layers and of its output summary."""
    cascade_init: str = "diverse"
    """FLAIR's k actors and k critics at step 0: diverse (each drawn on its own by ``init``)
    | shared (all k start as copies of the first; the paper's Figure 6 ablation). With shared
    weights the actors still differ from the first update on, since actor i sees the items
    of actors < i."""
    init: str = "xavier"
    """Weight init: xavier (uniform, zero bias) | gaussian (N(0, init_std)) |
    xavier+gaussian (xavier hidden layers, N(0, init_std) output layers)."""
    init_std: float = 0.01
    """Standard deviation of the Gaussian init."""
    query_noise_start: float = 0.2
    """Std of the Gaussian noise added to queries at step 0, in units of the query range."""
    query_noise_end: float = 0.02
    """Std of the query noise after ``query_noise_decay`` env steps."""
    query_noise_decay: int = 200_000
    """Env steps of the linear query-noise decay ("actor decay")."""
    epsilon_start: float = 0.2
    """ε of the ε-mixing selection exploration at step 0."""
    epsilon_end: float = 0.01
    """ε after ``epsilon_decay`` env steps."""
    epsilon_decay: int = 200_000
    """Env steps of the linear ε decay ("critic decay")."""
    exploration_pool: str = "candidates"
    """Pool of the ε-mixing draws: candidates (the retrieved k) | catalog (all items)."""
    index_kind: str = "flat"
    """faiss index the agent retrieves with in training (acting and every target search):
    flat (exact) | hnsw | ivf (approximate; each evaluation reports its recall@1 against the
    exact search on the evaluation's queries) | auto (flat below 50 000 items, else hnsw)."""
    index_nlist: int = 0
    """IVF index: inverted lists (0: about 4 sqrt(N))."""
    index_nprobe: int = 0
    """IVF index: lists probed per query (0: max(8, nlist / 64))."""
    index_ef_search: int = 0
    """HNSW index: efSearch, the candidate pool of a query (0: 64)."""
    obs_embed_dim: int = 8
    """MineWorld observation encoder: size of each grid cell's embedding."""
    obs_hidden: int = 128
    """MineWorld observation encoder: width of the state feature after the cell embeddings."""
    oracle_chunk: int = 65_536
    """DQN oracle: catalog items scored per chunk (bounds memory of whole-catalog scoring)."""
    grad_clip: float = 10.0
    """Max global gradient norm of every optimiser step (0 = no clipping)."""
    selection_anchor: float = 1.0
    """FLAIR, discrete envs: weight of the selection anchor in actor i's loss, the squared
    distance from its query to the item the selection Q ranks best among the
    ``anchor_neighbours`` nearest items of the query, items retrieved by actors < i
    excluded. It keeps queries on the item manifold and their candidates on the selection
    Q's choice (critic alone: queries saturate in a box corner; MineWorld needs it). On the
    10 000-item RecSim it pinned every query to the region it started in, whatever the
    state (docs/results/learning-notes.md "RecSim-10k"): the RecSim presets set 0. 0 = the
    paper's loss."""
    selection_ascent: float = 0.0
    """FLAIR: weight of ``-Q_sel(s, q_i)`` in actor i's loss: each query also climbs the
    selection Q evaluated at the query itself (as Wolpertinger's actor does). With a
    two-tower selection Q this gradient is state-dependent from the first updates, while
    the cascaded critics still have to learn the landscape. 0 = the paper's actor loss."""
    anchor_neighbours: int = 16
    """FLAIR: nearest items of each query the selection anchor ranks (at least k are used)."""
    anchor_rows: int = 64
    """FLAIR: rows of each batch the selection anchor is computed on (the batch is a uniform
    sample, so its first rows are one too); 0 = every row. 64 is the batch size it was
    validated at; at batch 256 the 16-neighbour search for every row would double the
    update's cost."""
    offline_safeguard: str = "bc"
    """Training from a decision log (``flair-rec train --logs``; ignored online): what keeps
    the policy on items the log supports. bc (behaviour-regularised actors, TD3+BC, Fujimoto
    & Gu 2021: actor loss ``-lambda Q + |q_i - logged item|^2``, ``lambda = bc_alpha /
    mean|Q|``) | cql (conservative selection Q, Kumar et al. 2020:
    ``cql_alpha * (logsumexp_c Q(s, c) - Q(s, logged item))`` added to its TD loss, c over
    the actors' candidates, ``cql_samples`` uniform catalog items and the logged item) |
    cql+bc | none (docs/training.md "Training from logs", docs/results/offline.md)."""
    cql_alpha: float = 1.0
    """Offline ``cql``: weight of the conservative penalty in the selection Q's loss."""
    cql_samples: int = 16
    """Offline ``cql``: uniform catalog items per state in the penalty's logsumexp, next to
    the actors' k candidates and the logged item (items the actors do not propose yet)."""
    bc_alpha: float = 2.5
    """Offline ``bc``: TD3+BC's alpha; larger trusts the critics more, smaller stays nearer
    the logged items (2.5: the paper's value)."""
    td3: tuple[str, ...] = ()
    """FLAIR (and its variants), DDPG k-NN, DDPG2 k-NN and DDPG: which of TD3's three changes
    to run, a list of any of twin | smoothing | delay ([] = none: the agent as published).
    The changes of TD3 (Fujimoto et al. 2018): twin, the selection Q is a clipped double Q
    (two critics; their minimum scores the candidates, the TD target and selection.onnx; its
    target moves with the actors); smoothing, clipped Gaussian noise (``target_noise``,
    ``target_noise_clip``) on the target actors' queries at s' before the TD target
    retrieves their candidates; delay, the actors and their targets (and the twin's target)
    move once per ``policy_delay`` updates, the selection Q and the retrieval critics every
    update. The savo and td3 agents always run all three."""
    policy_delay: int = 2
    """SAVO and TD3 (and ``td3 = ["delay"]``): the actors and their target networks are
    updated once per ``policy_delay`` updates of the critics (TD3's delayed policy updates;
    1 = every update)."""
    target_noise: float = 0.1
    """SAVO and TD3 (and ``td3 = ["smoothing"]``; target policy smoothing): std of the
    Gaussian noise added to the target actors' proposals at s' before the TD target scores
    them (the retrieval agents: before their candidates are retrieved), in units of the
    query range (0.1 = TD3's 0.2 on a [-1, 1] action box; 0 = no smoothing)."""
    target_noise_clip: float = 0.25
    """SAVO and TD3 (and ``td3 = ["smoothing"]``): the target smoothing noise is clipped to
    +- this, in units of the query range (0.25 = TD3's 0.5 on a [-1, 1] action box)."""
    diversity_weight: float = 0.1
    """flair-diversity: weight lambda of the list diversity in the actors' loss, which
    becomes FLAIR's minus ``lambda * mean_{i<j} |q_i - q_j|`` (the mean pairwise L2
    distance of the k queries, in representation units; 0 = FLAIR's loss)."""
    sac_alpha_init: float = 0.1
    """sac-knn: initial entropy temperature alpha (then learned towards the target
    entropy, Haarnoja et al. 2018)."""
    sac_target_entropy: float = -1.0
    """sac-knn: target entropy per query dimension, measured on the policy squashed into
    [-1, 1]^D: the target is ``sac_target_entropy * D`` (-1 = SAC's ``-dim(A)``)."""
    cem_samples: int = 64
    """CEM: actions sampled from the search Gaussian at each iteration (QT-Opt: 64); in
    discrete envs each sample is mapped to its nearest item."""
    cem_elites: int = 6
    """CEM: the best samples by Q (of ``cem_samples``) that the Gaussian's mean and std are
    refitted to after each iteration (QT-Opt: 6 of 64)."""
    cem_iterations: int = 2
    """CEM: sample-score-refit rounds of one search; the best action scored in any round is
    the one acted on (QT-Opt: 2)."""

    def __post_init__(self) -> None:
        checks = [
            ("k", self.k >= 1, self.k),
            ("gamma", 0.0 <= self.gamma <= 1.0, self.gamma),
            ("tau", 0.0 < self.tau <= 1.0, self.tau),
            ("batch_size", self.batch_size >= 1, self.batch_size),
            ("list_encoder", self.list_encoder in LIST_ENCODERS, self.list_encoder),
            ("cascade_init", self.cascade_init in ("diverse", "shared"), self.cascade_init),
            ("init", self.init in INITS, self.init),
            ("exploration_pool", self.exploration_pool in ("candidates", "catalog"),
             self.exploration_pool),
            ("index_kind", self.index_kind in ("flat", "hnsw", "ivf", "auto"), self.index_kind),
            ("index_nlist", self.index_nlist >= 0, self.index_nlist),
            ("index_nprobe", self.index_nprobe >= 0, self.index_nprobe),
            ("index_ef_search", self.index_ef_search >= 0, self.index_ef_search),
            ("encoder_dim", self.encoder_dim >= 1, self.encoder_dim),
            ("epsilon_start", 0.0 <= self.epsilon_start <= 1.0, self.epsilon_start),
            ("epsilon_end", 0.0 <= self.epsilon_end <= 1.0, self.epsilon_end),
            ("query_noise_start", self.query_noise_start >= 0.0, self.query_noise_start),
            ("query_noise_end", self.query_noise_end >= 0.0, self.query_noise_end),
            ("selection_anchor", self.selection_anchor >= 0.0, self.selection_anchor),
            ("selection_ascent", self.selection_ascent >= 0.0, self.selection_ascent),
            ("anchor_neighbours", self.anchor_neighbours >= 1, self.anchor_neighbours),
            ("anchor_rows", self.anchor_rows >= 0, self.anchor_rows),
            ("selection_form", self.selection_form in FORMS, self.selection_form),
            ("critic_form", self.critic_form in FORMS, self.critic_form),
            ("selection_link", self.selection_link in LINKS, self.selection_link),
            ("tower_dim", self.tower_dim >= 1, self.tower_dim),
            ("critic_target", self.critic_target in ("td", "selection", "query"),
             self.critic_target),
            ("offline_safeguard", self.offline_safeguard in OFFLINE_SAFEGUARDS,
             self.offline_safeguard),
            ("cql_alpha", self.cql_alpha >= 0.0, self.cql_alpha),
            ("cql_samples", self.cql_samples >= 0, self.cql_samples),
            ("bc_alpha", self.bc_alpha > 0.0, self.bc_alpha),
            ("policy_delay", self.policy_delay >= 1, self.policy_delay),
            ("target_noise", self.target_noise >= 0.0, self.target_noise),
            ("target_noise_clip", self.target_noise_clip >= 0.0, self.target_noise_clip),
            ("diversity_weight", self.diversity_weight >= 0.0, self.diversity_weight),
            ("sac_alpha_init", self.sac_alpha_init > 0.0, self.sac_alpha_init),
            ("sac_target_entropy", math.isfinite(self.sac_target_entropy),
             self.sac_target_entropy),
            ("cem_samples", self.cem_samples >= 1, self.cem_samples),
            ("cem_elites", self.cem_elites >= 1, self.cem_elites),
            ("cem_iterations", self.cem_iterations >= 1, self.cem_iterations),
        ]
        for name, ok, value in checks:
            if not ok:
                raise ConfigError(f"agent.{name}: invalid value {value!r}")
        if self.tower_skip and self.selection_form != "two-tower":
            raise ConfigError("agent.tower_skip=true needs agent.selection_form='two-tower', "
                              f"got {self.selection_form!r}")
        if self.selection_link == "logistic" and self.gamma != 0.0:
            raise ConfigError(f"agent.selection_link='logistic' models a reward probability "
                              f"and needs agent.gamma=0, got gamma={self.gamma!r} (the RecSim "
                              f"presets set the link for FLAIR: add --set "
                              f"agent.selection_link=identity to discount)")
        if isinstance(self.td3, str) or not isinstance(self.td3, list | tuple) or any(
                trick not in TD3_TRICKS for trick in self.td3):
            raise ConfigError(f"agent.td3: invalid value {self.td3!r} (expected a list of "
                              f"any of: {', '.join(TD3_TRICKS)})")
        object.__setattr__(self, "td3", tuple(self.td3))
        if self.cem_elites > self.cem_samples:
            raise ConfigError(f"agent.cem_elites: invalid value {self.cem_elites!r} (more "
                              f"elites than agent.cem_samples = {self.cem_samples})")
        for name in ("selection_hidden", "actor_hidden", "critic_hidden", "tower_state_hidden"):
            value = getattr(self, name)
            value = tuple(int(v) for v in value)
            if any(v < 1 for v in value):
                raise ConfigError(f"agent.{name}: hidden sizes must be >= 1, got {value!r}")
            object.__setattr__(self, name, value)

    def replace(self, **changes: Any) -> AgentConfig:
        """A copy with some fields changed (validated)."""
        return dataclasses.replace(self, **changes)


LIST_ENCODERS = ("deepset", "bilstm", "transformer", "identity")
INITS = ("xavier", "gaussian", "xavier+gaussian")
FORMS = ("mlp", "two-tower")
LINKS = ("identity", "logistic")
OFFLINE_SAFEGUARDS = ("cql", "bc", "cql+bc", "none")
TD3_TRICKS = ("twin", "smoothing", "delay")
"""The values of ``AgentConfig.td3``: TD3's clipped double Q, target smoothing and delayed
actor updates."""


# ----------------------------------------------------------------------------- options

# Which agent reads which AgentConfig field is declared by each agent class (its OPTIONS and
# OFFLINE_OPTIONS, flair_rec/agents/base.py; read torch-free by flair_rec.registry). The
# fields every agent reads are SHARED_OPTIONS; the groups below name fields that several
# agents read together, for their declarations. tests/test_agent_options.py records the
# fields every agent reads while it is built, acts and updates, and keeps both true.
SHARED_OPTIONS: tuple[str, ...] = (
    "gamma", "tau", "batch_size", "lr", "selection_hidden", "selection_form", "selection_link",
    "tower_dim", "tower_skip", "tower_state_hidden", "init", "init_std", "grad_clip")
"""Fields every agent reads (the selection Q-network, its TD update, the initialisation)."""
ACTOR_OPTIONS = ("actor_lr", "actor_hidden")
"""A trained actor."""
CRITIC_OPTIONS = ("critic_lr", "critic_hidden", "critic_form")
"""A retrieval critic (FLAIR's cascaded critics, SAVO's surrogates, DDPG2's Q_ret, ...)."""
QUERY_NOISE_OPTIONS = ("query_noise_start", "query_noise_end", "query_noise_decay")
"""Gaussian exploration noise on queries / actions."""
EPSILON_OPTIONS = ("epsilon_start", "epsilon_end", "epsilon_decay")
"""ε-mixing over the candidates (or the catalog)."""
RETRIEVAL_OPTIONS = ("exploration_pool", "index_kind", "index_nlist", "index_nprobe",
                     "index_ef_search")
"""Retrieving candidates from the catalog (the training index) and mixing over them."""
OBS_ENCODER_OPTIONS = ("obs_embed_dim", "obs_hidden")
"""MineWorld's observation encoder (any agent of a discrete env)."""
TD3_SCHEDULE_OPTIONS = ("policy_delay", "target_noise", "target_noise_clip")
"""TD3's delayed updates and target smoothing (savo and td3 always run them)."""
TD3_OPTIONS = ("td3", *TD3_SCHEDULE_OPTIONS)
"""The option ``agent.td3`` and what its tricks read."""
OFFLINE_SAFEGUARD_OPTIONS = ("offline_safeguard", "cql_alpha", "cql_samples", "bc_alpha")
"""Read only when training from a decision log (``flair-rec train --logs``)."""


def config_arguments(table: dict[str, Any]) -> dict[str, Any]:
    """An ``[agent]`` table's values as ``AgentConfig`` arguments: TOML's lists become the
    tuples the frozen config holds."""
    return {key: tuple(value) if isinstance(value, list) else value
            for key, value in table.items()}


def field_docs(cls: type = AgentConfig) -> dict[str, str]:
    """``{field: docstring}`` of a dataclass whose fields are documented by a string literal
    after each (AgentConfig), read from the source with ``ast`` (no import of the agents)."""
    import ast
    import inspect
    import textwrap

    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body  # type: ignore[attr-defined]
    out: dict[str, str] = {}
    for node, after in zip(body, body[1:], strict=False):
        if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
                and isinstance(after, ast.Expr) and isinstance(after.value, ast.Constant)
                and isinstance(after.value.value, str)):
            out[node.target.id] = inspect.cleandoc(after.value.value)
    return out


@runtime_checkable
class Agent(Protocol):
    """What the training loop, export and rollouts use of an agent."""

    config: AgentConfig
    spec: EnvSpec
    query_shape: tuple[int, ...] | None
    """Shape of ``Decision.queries`` per row (the replay buffer's ``query_shape``)."""

    def act(self, obs: np.ndarray, *, explore: bool, step: int = 0) -> Decision:
        """Decide for ``obs`` (B, *obs_shape); ``step`` (env steps so far) drives decays."""
        ...

    def update(self, batch: Batch) -> dict[str, float]:
        """One gradient step of every network on ``batch``; returns metrics."""
        ...

    def state_dict(self) -> dict:
        """Networks, target networks, optimisers and exploration RNG state."""
        ...

    def load_state_dict(self, state: dict) -> None:
        """Restore what ``state_dict`` returned."""
        ...

    def retrieval_module(self) -> torch.nn.Module:
        """state (B, S) float32 -> queries (B, q, D) float32, deterministic."""
        ...

    def selection_module(self) -> torch.nn.Module:
        """state (B, S), items (B, n, D) -> scores (B, n)."""
        ...


__all__ = ["ACTOR_OPTIONS", "CRITIC_OPTIONS", "EPSILON_OPTIONS", "INITS", "LIST_ENCODERS",
           "OBS_ENCODER_OPTIONS", "OFFLINE_SAFEGUARD_OPTIONS", "QUERY_NOISE_OPTIONS",
           "RETRIEVAL_OPTIONS", "SHARED_OPTIONS", "TD3_OPTIONS", "TD3_SCHEDULE_OPTIONS",
           "TD3_TRICKS", "Agent", "AgentConfig", "Decision", "EnvSpec", "field_docs"]
