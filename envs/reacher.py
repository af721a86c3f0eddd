"""Complex-action Reacher: MuJoCo ``Reacher-v5`` behind a D-dimensional action.

The agent's D-dimensional action goes through one of two fixed non-linear
matrix transforms to the arm's 2 torques; which one is drawn at every reset
and shown in the observation (FLAIR paper, section 5.3).
"""

from __future__ import annotations

import math
import os
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.envs.mujoco.reacher_v5 import ReacherEnv

from flair_rec.errors import ConfigError

# Headless hosts (CI, servers) have no display for MuJoCo's default GLFW
# renderer; off-screen EGL rendering works there. Read when a viewer is built.
if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
    os.environ["MUJOCO_GL"] = "egl"

REACHER_OBS_DIM = 10
HIDDEN_DIM = 16  # width of the fixed transform's hidden layer
# Finite bounds of the observation (Reacher-v5 declares +-inf): cos/sin of the
# joint angles; target x/y (slide joints limited to +-0.27); joint velocities,
# whose terminal value under the largest torque is gear / damping = 200 rad/s
# (1000 leaves a wide margin); fingertip - target (links 0.21 long); switch.
OBS_HIGH = np.array([1, 1, 1, 1, 0.27, 0.27, 1000, 1000, 1, 1, 1], dtype=np.float64)
OBS_HIGH.setflags(write=False)


class ActionTransform:
    """Fixed map ``a (D,) in [-1, 1] -> torques (2,)``: ``tanh(W2 tanh(W1 a + b1) + b2)``.

    The output lies in (-1, 1) and is scaled affinely to the torque range.
    The weights are scaled so the hidden and output pre-activations have unit
    variance for uniform actions: the map is smooth, reaches most of the torque
    range, and is far from linear.
    """

    def __init__(
        self, action_dim: int, low: np.ndarray, high: np.ndarray, rng: np.random.Generator
    ) -> None:
        # uniform a in [-1, 1] has variance 1/3
        self.w1 = rng.normal(0.0, math.sqrt(3.0 / action_dim), size=(HIDDEN_DIM, action_dim))
        self.b1 = rng.normal(0.0, 0.3, size=HIDDEN_DIM)
        self.w2 = rng.normal(0.0, 1.5 / math.sqrt(HIDDEN_DIM), size=(2, HIDDEN_DIM))
        self.b2 = rng.normal(0.0, 0.1, size=2)
        self.center = (high + low) / 2.0
        self.half_range = (high - low) / 2.0
        self._unit_range = bool(np.all(self.center == 0.0) and np.all(self.half_range == 1.0))
        self._make_buffers()

    def _make_buffers(self) -> None:
        # augmented forms for ``single``: [W | b] and inputs with a trailing 1;
        # the views share memory with the buffers, so rebuild them on unpickling
        self._w1_aug = np.ascontiguousarray(np.hstack([self.w1, self.b1[:, None]]))
        self._w2_aug = np.ascontiguousarray(np.hstack([self.w2, self.b2[:, None]]))
        self._input = np.ones(self.w1.shape[1] + 1)
        self._input_view = self._input[:-1]
        self._hidden = np.ones(HIDDEN_DIM + 1)
        self._hidden_view = self._hidden[:-1]

    def __getstate__(self) -> dict[str, Any]:
        return {k: v for k, v in self.__dict__.items() if not k.startswith("_")}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._unit_range = bool(np.all(self.center == 0.0) and np.all(self.half_range == 1.0))
        self._make_buffers()

    def __call__(self, action: np.ndarray) -> np.ndarray:
        """(D,) or (B, D) actions -> (2,) or (B, 2) float64 torques."""
        hidden = np.tanh(action @ self.w1.T + self.b1)  # (..., H)
        return self.center + self.half_range * np.tanh(hidden @ self.w2.T + self.b2)  # (..., 2)

    def single(self, action: np.ndarray) -> np.ndarray:
        """Fast path of ``__call__`` for one (D,) action, clipped to [-1, 1] (the env's step).

        Biases are folded into augmented matrices and buffers are reused, so a
        step costs five small numpy calls.
        """
        np.clip(action, -1.0, 1.0, out=self._input_view)  # buffer (D + 1,), last entry 1
        np.matmul(self._w1_aug, self._input, out=self._hidden_view)  # buffer (H + 1,)
        np.tanh(self._hidden_view, out=self._hidden_view)
        out = self._w2_aug @ self._hidden  # (2,), a new array
        np.tanh(out, out=out)
        if not self._unit_range:
            out *= self.half_range
            out += self.center
        return out


class ComplexReacherEnv(gym.Env):
    """MuJoCo Reacher-v5 with a complex, switching, D-dimensional action space.

    ## Description
    The two-link planar arm of gymnasium's ``Reacher-v5`` must bring its
    fingertip to a random target. The agent does not command the 2 torques
    directly: its ``action_dim``-dimensional action is mapped to them by one of
    two fixed non-linear transforms ``tanh(W2 tanh(W1 a + b1) + b2)`` (scaled to
    the torque range). A binary switch drawn at every reset picks the
    transform for the episode. The matrices come from ``transform_seed`` and
    never change during the env's life (independent of the episode RNG).

    ## Action Space
    ``Box(-1, 1, (action_dim,), float32)`` (50 by default; 5 for
    ``FlairRec/Reacher-d5-v0``). ``env.unwrapped.torques(action, switch)`` gives
    the torques an action maps to.

    ## Observation Space
    ``Box(-OBS_HIGH, OBS_HIGH, (11,), float64)``: Reacher-v5's 10 values (cos
    and sin of the two joint angles, target x/y, joint velocities, fingertip -
    target x/y) followed by the switch (0.0 or 1.0). Reacher-v5 declares
    infinite bounds; these are finite physical bounds (see ``OBS_HIGH``).

    ## Rewards
    Reacher-v5's: ``reward_dist`` (minus the fingertip-target distance) plus
    ``reward_ctrl`` (minus the squared torques), both in ``info``; ``info``
    also has ``torques`` (2,) and ``switch``.

    ## Starting State
    Reacher-v5's (arm angles and velocities with small uniform noise, target
    uniform in a disc of radius 0.2) plus the switch, uniform over {0, 1};
    all drawn from ``np_random``.

    ## Episode End
    Never terminated; truncated after ``max_episode_steps`` steps (250, Table 1
    of the paper).

    ## Arguments
    ``action_dim`` (50), ``max_episode_steps`` (250), ``transform_seed`` (0),
    ``render_mode`` (passed to Reacher-v5: "rgb_array", "depth_array", or
    "human" with a display), ``reward_dist_weight`` (1),
    ``reward_control_weight`` (1).
    """

    # "human" also works (passed through to Reacher-v5) where a display exists;
    # it is not declared so that check_env's render checks pass on headless hosts.
    metadata = {"render_modes": ["rgb_array", "depth_array"], "render_fps": 50}

    def __init__(
        self,
        *,
        action_dim: int = 50,
        max_episode_steps: int = 250,
        transform_seed: int = 0,
        render_mode: str | None = None,
        reward_dist_weight: float = 1.0,
        reward_control_weight: float = 1.0,
    ) -> None:
        if action_dim < 1:
            raise ConfigError(f"Reacher: action_dim={action_dim} must be >= 1")
        if max_episode_steps < 1:
            raise ConfigError(f"Reacher: max_episode_steps={max_episode_steps} must be >= 1")
        self.action_dim = action_dim
        self.max_episode_steps = max_episode_steps
        self.transform_seed = transform_seed
        self.render_mode = render_mode
        self._reacher_kwargs = {
            "render_mode": render_mode,
            "reward_dist_weight": reward_dist_weight,
            "reward_control_weight": reward_control_weight,
        }
        self._reacher = ReacherEnv(**self._reacher_kwargs)
        self.metadata = {**self.metadata, "render_fps": self._reacher.metadata["render_fps"]}
        torque_space = self._reacher.action_space
        low = torque_space.low.astype(np.float64)
        high = torque_space.high.astype(np.float64)
        rng = np.random.default_rng(transform_seed)
        self.transforms = (
            ActionTransform(action_dim, low, high, rng),
            ActionTransform(action_dim, low, high, rng),
        )
        self.action_space = spaces.Box(-1.0, 1.0, (action_dim,), np.float32)
        self.observation_space = spaces.Box(-OBS_HIGH, OBS_HIGH, dtype=np.float64)
        self.switch = 0
        self._steps = 0
        self._reward_dist_weight = float(reward_dist_weight)
        self._reward_control_weight = float(reward_control_weight)
        self._obs = np.zeros(REACHER_OBS_DIM + 1, dtype=np.float64)
        self._bind()

    def torques(self, action: np.ndarray, switch: int) -> np.ndarray:
        """Torques ``(2,)`` (or ``(B, 2)``) that ``action`` maps to under transform ``switch``."""
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        return self.transforms[switch](action)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        # the inner Reacher draws from this env's generator (one RNG for everything)
        self._reacher.np_random = self.np_random
        self._reacher.reset()  # MujocoEnv.reset without a seed keeps that generator
        self.switch = int(self.np_random.integers(2))
        self._obs[REACHER_OBS_DIM] = self.switch
        self._steps = 0
        self._obs[:REACHER_OBS_DIM] = self._reacher._get_obs()
        return self._obs.copy(), {"switch": self.switch}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        torques = self.transforms[self.switch].single(action)  # (2,)
        reacher = self._reacher
        reacher.do_simulation(torques, reacher.frame_skip)
        if self.render_mode == "human":
            reacher.render()
        # Reacher-v5's observation and reward, from views bound once (``_bind``)
        # rather than by-name lookups each step; test_reacher checks they match
        # Reacher-v5's own step exactly.
        np.cos(self._theta, out=self._obs_cos)
        np.sin(self._theta, out=self._obs_sin)
        np.copyto(self._obs_target, self._target_qpos)
        np.copyto(self._obs_velocity, self._joint_qvel)
        np.subtract(self._fingertip, self._target, out=self._vec)  # (3,)
        np.copyto(self._obs_vec, self._vec_xy)
        reward_dist = -math.sqrt(float(self._vec @ self._vec)) * self._reward_dist_weight
        t0, t1 = float(torques[0]), float(torques[1])
        reward_ctrl = -(t0 * t0 + t1 * t1) * self._reward_control_weight
        self._steps += 1
        info = {
            "reward_dist": reward_dist,
            "reward_ctrl": reward_ctrl,
            "torques": torques,
            "switch": self.switch,
        }
        truncated = self._steps >= self.max_episode_steps
        return self._obs.copy(), reward_dist + reward_ctrl, False, truncated, info

    def render(self) -> Any:
        return self._reacher.render()

    def close(self) -> None:
        self._reacher.close()

    def _bind(self) -> None:
        """Views into MuJoCo's data and the observation buffer (rebuilt on unpickling)."""
        data = self._reacher.data
        self._theta = data.qpos[:2]
        self._target_qpos = data.qpos[2:]
        self._joint_qvel = data.qvel[:2]
        self._fingertip = data.body("fingertip").xpos  # (3,) view, updated by mj_step
        self._target = data.body("target").xpos
        self._vec = np.zeros(3)
        self._vec_xy = self._vec[:2]
        obs = self._obs  # (11,): cos(theta) sin(theta) target qvel fingertip-target switch
        self._obs_cos, self._obs_sin = obs[0:2], obs[2:4]
        self._obs_target, self._obs_velocity, self._obs_vec = obs[4:6], obs[6:8], obs[8:10]

    def state_dict(self) -> dict[str, Any]:
        """The simulation and episode state as arrays and numbers (no pickle needed).

        With :meth:`load_state_dict` on an env built with the same arguments (and the
        generator state of ``np_random``), the copy continues exactly where this one is.
        """
        reacher = self._reacher
        return {"qpos": reacher.data.qpos.copy(), "qvel": reacher.data.qvel.copy(),
                "time": float(reacher.data.time),
                "goal": None if not hasattr(reacher, "goal") else np.copy(reacher.goal),
                "switch": self.switch, "steps": self._steps, "obs": self._obs.copy()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`."""
        reacher = self._reacher
        reacher.set_state(np.asarray(state["qpos"], dtype=np.float64),
                          np.asarray(state["qvel"], dtype=np.float64))
        reacher.data.time = float(state["time"])
        if state["goal"] is not None:
            reacher.goal = np.asarray(state["goal"], dtype=np.float64)
        self.switch, self._steps = int(state["switch"]), int(state["steps"])
        self._obs[...] = np.asarray(state["obs"], dtype=np.float64)  # in place: _bind's views
        if self._np_random is not None:
            reacher.np_random = self._np_random

    # MuJoCo's model/data are rebuilt from the XML on unpickling; keep the
    # simulation state, the RNG and the episode counters so a copy continues
    # exactly where the original is.
    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        reacher = state.pop("_reacher")
        state["_sim"] = {
            "qpos": reacher.data.qpos.copy(),
            "qvel": reacher.data.qvel.copy(),
            "time": float(reacher.data.time),
            "goal": None if not hasattr(reacher, "goal") else np.copy(reacher.goal),
        }
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        sim = state.pop("_sim")
        self.__dict__.update(state)
        self._reacher = ReacherEnv(**self._reacher_kwargs)
        self._reacher.set_state(sim["qpos"], sim["qvel"])
        self._reacher.data.time = sim["time"]
        if sim["goal"] is not None:
            self._reacher.goal = sim["goal"]
        if self._np_random is not None:
            self._reacher.np_random = self._np_random
        self._bind()
