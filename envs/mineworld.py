"""MineWorld: the mining grid world of the FLAIR paper (Appendix A.1).

The agent walks an 8x8 grid to a goal; mines block the way and are removed
with pick-axe tools. Each tool works on exactly one mine type, so the action
space is large (4 moves + ``num_tools`` tools) and structured, and the agent
sees it only through noisy hand-made action representations.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from flair_rec.envs.capabilities import EnvCapabilities, Reference
from flair_rec.envs.mineworld_planner import _search, optimal_return
from flair_rec.envs.mineworld_rules import (  # noqa: F401 - the rules, importable from here too
    AGENT,
    BREAK,
    DIRECTION_OFFSETS,
    DOWN,
    EMPTY,
    GOAL,
    GRID_SIZE,
    LAMBDA_GOAL,
    LEFT,
    MAX_TOOLS,
    MINE,
    NUM_BASIC_MINES,
    NUM_MINE_TYPES,
    NUM_MOVES,
    R_BONUS,
    R_GOAL,
    R_STEP,
    R_TOOL,
    RIGHT,
    UP,
)
from flair_rec.errors import ConfigError

_MAX_LAYOUT_DRAWS = 10_000


@dataclass(frozen=True)
class Tool:
    """One pick-axe: works on exactly one mine type."""

    mine: int
    """mine type id (0..19) the tool can be applied to."""
    result: int
    """``BREAK`` (-1): the mine becomes empty; otherwise the basic mine id it turns into."""


def build_toolset(num_tools: int) -> list[Tool]:
    """The fixed tool set of ``num_tools`` tools (deterministic, part of the env definition).

    Half the tools (at most 10) are basic: tool ``b`` breaks basic mine ``b``.
    The others are complex tools handed out round-robin over complex mines
    10, 11, ...: in the first round complex mine ``10 + j`` gets a breaker when
    ``j`` is even and a converter into basic ``j mod n_basic`` (which has a
    breaker) when ``j`` is odd; later rounds add the remaining results (break,
    then converters into basics ``j+1, j+2, ...`` cyclically). With 100 tools:
    10 basic breakers + 9 tools for each of the 10 complex mines; with 10
    tools: breakers for basics 0..4 and one tool for each of complex 10..14
    (10, 12, 14 broken directly; 11 -> basic 1, 13 -> basic 3).
    """
    if not 1 <= num_tools <= MAX_TOOLS:
        raise ConfigError(f"MineWorld: num_tools={num_tools} must be in [1, {MAX_TOOLS}]")
    num_basic = min(NUM_BASIC_MINES, math.ceil(num_tools / 2))
    tools = [Tool(mine=b, result=BREAK) for b in range(num_basic)]
    num_complex_types = NUM_MINE_TYPES - NUM_BASIC_MINES
    options: list[list[int]] = []
    for j in range(num_complex_types):
        first = BREAK if j % 2 == 0 else j % num_basic
        rest = [BREAK] if first != BREAK else []
        rest += [(j + 1 + i) % NUM_BASIC_MINES for i in range(NUM_BASIC_MINES)]
        options.append([first] + [r for r in rest if r != first])
    remaining = num_tools - num_basic
    # with few tools, use few complex mine types so that each gets a tool
    active = min(num_complex_types, remaining)
    round_index = 0
    while remaining > 0:
        for j in range(active):
            if remaining == 0:
                break
            tools.append(Tool(mine=NUM_BASIC_MINES + j, result=options[j][round_index]))
            remaining -= 1
        round_index += 1
    return tools


def breakable_mines(tools: list[Tool]) -> list[int]:
    """Mine types that the tool set can remove with one or two tools, sorted."""
    basic_broken = {t.mine for t in tools if t.mine < NUM_BASIC_MINES and t.result == BREAK}
    out = set(basic_broken)
    for t in tools:
        if t.mine >= NUM_BASIC_MINES and (t.result == BREAK or t.result in basic_broken):
            out.add(t.mine)
    return sorted(out)


class MineWorldEnv(EnvCapabilities, gym.Env):
    """Mining grid world of the FLAIR paper, Appendix A.1.

    ## Description
    An agent on an 8x8 grid must reach a goal cell as fast as possible. Mines
    block cells; a pick-axe tool applied to the mine the agent faces breaks
    it or turns a complex mine into a basic one. There are 20 mine types:
    ids 0-9 are basic, 10-19 complex. Each tool applies to exactly one mine
    type: basic tools break their basic mine, complex tools either break their
    complex mine or turn it into one basic type. Every mine that is placed can
    be removed with one or two tools (see ``build_toolset``); with few tools
    (e.g. the 10-tool variant) only mine types the tools can remove are placed.

    ## Action Space
    ``Discrete(4 + num_tools)``. 0-3: move up, down, left, right -- the agent
    turns to that direction, then steps forward unless a mine or the border is
    in the way (a blocked move still turns). ``4 + t``: apply tool ``t`` to the
    cell the agent faces; nothing happens unless that cell holds the tool's mine.
    ``env.unwrapped.tools[t]`` gives the tool's mine and result.

    ``action_representations`` ``(4 + num_tools, D)`` float32 in [0, 1] are the
    paper's hand-made 4-D vectors: (1) skill category (0 move, 1 tool),
    (2) movement (0 for tools; right, down, left, up = 1..4) / 4, (3) mine the
    tool applies to / 19, (4) result of the tool (basic id 0..9, break = 10) / 10;
    plus Gaussian noise of std ``action_noise`` (the complexity knob), then
    min-max rescaled per dimension to [0, 1]. The default 0.05 is about the
    gap between neighbouring tools (1/19 on dimension 3, 1/10 on dimension 4),
    so neighbouring tools become confusable while moves and tools, and
    distant tools, stay apart: with 100 tools the nearest noisy vector to an
    action's clean vector is that action for ~21% of actions, one of the 4
    nearest for ~57%, of the 10 nearest for ~84% (mean over 5 seeds; 0.02 gives
    58% / 98% / 100%). With ``representation_dim`` != 4 the noisy 4-D
    vectors are lifted by a fixed random map ``tanh((2x - 1) A)``, ``A`` (4, D),
    and rescaled to [0, 1]. Noise and lift come from ``representation_seed``,
    not from the episode RNG: they are fixed for the life of the env.

    ## Observation Space
    ``Box(0, 1, (8, 8, 3), float32)``: per cell (cell type / 3, mine id / 19,
    direction / 3). Cell types: empty 0, mine 1 (with its mine id), goal 2,
    agent 3 (with its direction: up 0, down 1, left 2, right 3). Fields that do
    not apply to a cell are 0.

    ## Rewards
    Formula (1) of the paper, each term in ``info``:
    ``reward_goal`` = R_Goal (1 - lambda_Goal N / N_max) on reaching the goal at
    step N; ``reward_step`` = R_Step (D_before - D_after) with D the Manhattan
    distance to the goal; ``reward_tool`` = R_Tool when a tool is applied to its
    mine; ``reward_bonus`` = R_Bonus when that removes the mine. R_Goal = 10,
    R_Step = R_Tool = R_Bonus = 0.1, lambda_Goal = 0.9, N_max = ``max_steps``.

    ## Starting State
    At every reset the agent cell, goal cell and ``num_mines`` mine cells are
    distinct cells drawn uniformly; the agent's direction and each mine's type
    (uniform over the placeable types) are drawn too, all from ``np_random``.
    A layout whose goal cannot be reached within ``max_steps`` would be
    re-drawn (it cannot happen with the default sizes; checked cheaply).
    With ``layout_seed`` set, the agent, goal and mine *cells* are drawn once
    from that seed and kept for the life of the env; the direction and every
    mine's type are still re-drawn at each reset (Appendix A: "each time when
    resetting the environment, the category of each mine will be randomly
    changed"). A fixed map makes a task learnable in a test budget: with new
    cells at every reset the agent must generalise over mazes.

    ## Episode End
    Terminated when the agent steps onto the goal; truncated after
    ``max_steps`` steps (100; the registered ids also set ``max_episode_steps``).

    ## Arguments
    ``num_tools`` (100; 10 in ``FlairRec/MineWorld-small-v0``), ``num_mines``
    (25), ``action_noise`` (0.05), ``representation_dim`` (4),
    ``representation_seed`` (0), ``max_steps`` (100), ``layout_seed`` (None:
    new cells at every reset).
    """

    metadata = {"render_modes": ["ansi"], "render_fps": 4}

    def __init__(
        self,
        *,
        num_tools: int = 100,
        num_mines: int = 25,
        action_noise: float = 0.05,
        representation_dim: int = 4,
        representation_seed: int = 0,
        max_steps: int = 100,
        layout_seed: int | None = None,
        render_mode: str | None = None,
    ) -> None:
        if not 0 <= num_mines <= GRID_SIZE * GRID_SIZE - 2:
            raise ConfigError(
                f"MineWorld: num_mines={num_mines} must be in [0, {GRID_SIZE * GRID_SIZE - 2}]"
            )
        if action_noise < 0 or not math.isfinite(action_noise):
            raise ConfigError(f"MineWorld: action_noise={action_noise} must be >= 0")
        if representation_dim < 1:
            raise ConfigError(f"MineWorld: representation_dim={representation_dim} must be >= 1")
        if max_steps < 1:
            raise ConfigError(f"MineWorld: max_steps={max_steps} must be >= 1")
        if layout_seed is not None and (isinstance(layout_seed, bool)
                                        or not isinstance(layout_seed, int) or layout_seed < 0):
            raise ConfigError(f"MineWorld: layout_seed={layout_seed!r} must be None or an int >= 0")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ConfigError(f"MineWorld: render_mode={render_mode!r} must be None or 'ansi'")
        self.num_tools = num_tools
        self.num_mines = num_mines
        self.action_noise = float(action_noise)
        self.representation_dim = representation_dim
        self.representation_seed = representation_seed
        self.max_steps = max_steps
        self.layout_seed = layout_seed
        self.render_mode = render_mode

        self.tools = build_toolset(num_tools)
        self.placeable_mines = breakable_mines(self.tools)
        # (mine type) -> list of (action, result); tools that work on it
        self.tools_for_mine: dict[int, list[tuple[int, int]]] = {m: [] for m in range(20)}
        for t, tool in enumerate(self.tools):
            self.tools_for_mine[tool.mine].append((NUM_MOVES + t, tool.result))
        self._tool_mine = [tool.mine for tool in self.tools]
        self._tool_result = [tool.result for tool in self.tools]

        self.num_actions = NUM_MOVES + num_tools
        self.action_space = spaces.Discrete(self.num_actions)
        self.observation_space = spaces.Box(0.0, 1.0, (GRID_SIZE, GRID_SIZE, 3), np.float32)
        self.action_representations = self._make_representations()  # (num_actions, D)

        n = GRID_SIZE * GRID_SIZE
        # layout_seed: agent cell, goal cell, then the mine cells, fixed for the env's life
        self._layout_cells = (
            None if layout_seed is None else np.random.default_rng(layout_seed).permutation(n)
        )
        self._mines: list[int] = [-1] * n  # flat cell -> mine id, -1 none
        self._agent = 0
        self._goal = 1
        self._direction = UP
        self._steps = 0
        self._obs = np.zeros((n, 3), dtype=np.float32)  # flat view of the (8, 8, 3) obs

    # ------------------------------------------------------------------ setup
    def _make_representations(self) -> np.ndarray:
        raw = np.zeros((self.num_actions, 4), dtype=np.float64)
        # moves: up, down, left, right are actions 0..3; the paper orders them
        # right, down, left, up on dimension 2 (1..4; 0 = not a move)
        raw[UP, 1], raw[DOWN, 1], raw[LEFT, 1], raw[RIGHT, 1] = 4, 2, 3, 1
        for t, tool in enumerate(self.tools):
            a = NUM_MOVES + t
            raw[a, 0] = 1.0
            raw[a, 2] = tool.mine
            raw[a, 3] = NUM_BASIC_MINES if tool.result == BREAK else tool.result
        raw /= np.array([1.0, 4.0, NUM_MINE_TYPES - 1, NUM_BASIC_MINES])
        rng = np.random.default_rng(self.representation_seed)
        noisy = raw + rng.normal(0.0, self.action_noise, size=raw.shape)
        reps = _minmax(noisy)
        if self.representation_dim != 4:
            lift = rng.normal(0.0, 1.0, size=(4, self.representation_dim))
            reps = _minmax(np.tanh((2.0 * reps - 1.0) @ lift))
        return reps.astype(np.float32)

    # --------------------------------------------------------------- gym API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        rng = self.np_random
        n = GRID_SIZE * GRID_SIZE
        for _ in range(_MAX_LAYOUT_DRAWS):
            cells = rng.permutation(n) if self._layout_cells is None else self._layout_cells
            self._agent = int(cells[0])
            self._goal = int(cells[1])
            self._direction = int(rng.integers(4))
            types = rng.choice(self.placeable_mines, size=self.num_mines)
            self._mines = [-1] * n
            for cell, mine in zip(cells[2 : 2 + self.num_mines], types, strict=True):
                self._mines[int(cell)] = int(mine)
            self._steps = 0
            if self._route_bound() <= self.max_steps:
                break
            if _search(self, self.max_steps) is not None:
                break
        else:
            raise ConfigError(
                f"MineWorld: no solvable layout in {_MAX_LAYOUT_DRAWS} draws with "
                f"max_steps={self.max_steps}, num_mines={self.num_mines}"
            )
        self._fill_obs()
        return self._obs.reshape(GRID_SIZE, GRID_SIZE, 3).copy(), {
            "distance": self._distance(self._agent)
        }

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        action = int(action)
        if not 0 <= action < self.num_actions:
            raise ValueError(f"MineWorld: action {action} outside [0, {self.num_actions})")
        self._steps += 1
        obs = self._obs
        before = self._distance(self._agent)
        reward_tool = 0.0
        reward_bonus = 0.0
        reward_goal = 0.0
        terminated = False
        if action < NUM_MOVES:
            self._direction = action
            target = self._neighbour(self._agent, action)
            if target >= 0 and self._mines[target] < 0:
                obs[self._agent] = 0.0
                self._agent = target
            obs[self._agent, 0] = 1.0
            obs[self._agent, 1] = 0.0
            obs[self._agent, 2] = action / 3.0
            if self._agent == self._goal:
                terminated = True
                reward_goal = R_GOAL * (1.0 - LAMBDA_GOAL * self._steps / self.max_steps)
        else:
            target = self._neighbour(self._agent, self._direction)
            tool = action - NUM_MOVES
            if target >= 0 and self._mines[target] == self._tool_mine[tool]:
                reward_tool = R_TOOL
                result = self._tool_result[tool]
                self._mines[target] = result
                if result == BREAK:
                    reward_bonus = R_BONUS
                    obs[target] = 0.0
                else:
                    obs[target, 1] = result / (NUM_MINE_TYPES - 1)
        after = self._distance(self._agent)
        reward_step = R_STEP * (before - after)
        reward = reward_goal + reward_step + reward_tool + reward_bonus
        truncated = not terminated and self._steps >= self.max_steps
        info = {
            "reward_goal": reward_goal,
            "reward_step": reward_step,
            "reward_tool": reward_tool,
            "reward_bonus": reward_bonus,
            "distance": after,
        }
        return obs.reshape(GRID_SIZE, GRID_SIZE, 3).copy(), reward, terminated, truncated, info

    def render(self) -> str | None:
        if self.render_mode != "ansi":
            return None
        arrows = "^v<>"
        rows = []
        for r in range(GRID_SIZE):
            line = []
            for c in range(GRID_SIZE):
                cell = r * GRID_SIZE + c
                if cell == self._agent:
                    line.append(f" {arrows[self._direction]} ")
                elif cell == self._goal:
                    line.append(" G ")
                elif self._mines[cell] >= 0:
                    line.append(f"{self._mines[cell]:>2d} ")
                else:
                    line.append(" . ")
            rows.append("".join(line))
        return "\n".join(rows) + "\n"

    # --------------------------------------------------------------- helpers
    @property
    def agent_cell(self) -> tuple[int, int]:
        """(row, col) of the agent."""
        return divmod(self._agent, GRID_SIZE)

    @property
    def goal_cell(self) -> tuple[int, int]:
        """(row, col) of the goal."""
        return divmod(self._goal, GRID_SIZE)

    @property
    def direction(self) -> int:
        """Direction the agent faces (UP, DOWN, LEFT, RIGHT = 0..3)."""
        return self._direction

    @property
    def steps(self) -> int:
        """Steps taken in the current episode."""
        return self._steps

    def mine_grid(self) -> np.ndarray:
        """(8, 8) int64 mine type per cell, -1 where there is no mine."""
        return np.array(self._mines, dtype=np.int64).reshape(GRID_SIZE, GRID_SIZE)

    def reference(self) -> Reference:
        """The scripted optimal planner (``mineworld_planner``): what a run is measured
        against (``flair_rec.envs.capabilities``)."""
        return Reference("planner", episode_return=self.planned_return)

    def planned_return(self, seed: int) -> float:
        """The planner's return of the episode of ``reset(seed=seed)`` (this env is reset);
        0.0 when no plan reaches the goal within the step budget."""
        self.reset(seed=seed)
        try:
            return optimal_return(self)
        except ValueError:  # no plan within the step budget: the episode earns its shaping only
            return 0.0

    def state_dict(self) -> dict[str, Any]:
        """The episode's mutable state as arrays and numbers (no pickle needed).

        With :meth:`load_state_dict` on an env built with the same arguments (and the
        generator state of ``np_random``), the copy continues exactly where this one is.
        """
        return {"mines": np.array(self._mines, dtype=np.int64), "agent": self._agent,
                "goal": self._goal, "direction": self._direction, "steps": self._steps,
                "obs": self._obs.copy()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`."""
        mines = np.asarray(state["mines"], dtype=np.int64)
        obs = np.asarray(state["obs"], dtype=np.float32)
        if mines.shape != (len(self._mines),) or obs.shape != self._obs.shape:
            raise ConfigError(f"MineWorld state: mines {mines.shape} / obs {obs.shape} do not "
                              f"fit the {GRID_SIZE}x{GRID_SIZE} grid")
        self._mines = [int(m) for m in mines]
        self._agent, self._goal = int(state["agent"]), int(state["goal"])
        self._direction, self._steps = int(state["direction"]), int(state["steps"])
        self._obs[...] = obs

    def set_state(
        self,
        *,
        agent: tuple[int, int],
        goal: tuple[int, int],
        direction: int,
        mines: dict[tuple[int, int], int],
        steps: int = 0,
    ) -> np.ndarray:
        """Place agent, goal and mines by hand (tests, demos); returns the observation."""
        cells = [agent, goal, *mines]
        flat = [r * GRID_SIZE + c for r, c in cells]
        if any(not (0 <= r < GRID_SIZE and 0 <= c < GRID_SIZE) for r, c in cells):
            raise ConfigError(
                f"MineWorld.set_state: a cell is outside the {GRID_SIZE}x{GRID_SIZE} grid"
            )
        if len(set(flat)) != len(flat):
            raise ConfigError("MineWorld.set_state: agent, goal and mines must be distinct cells")
        if not 0 <= direction < 4:
            raise ConfigError(f"MineWorld.set_state: direction={direction} must be in 0..3")
        if any(not 0 <= m < NUM_MINE_TYPES for m in mines.values()):
            raise ConfigError(f"MineWorld.set_state: mine types must be in 0..{NUM_MINE_TYPES - 1}")
        self._agent, self._goal = flat[0], flat[1]
        self._direction = direction
        self._mines = [-1] * (GRID_SIZE * GRID_SIZE)
        for cell, mine in zip(flat[2:], mines.values(), strict=True):
            self._mines[cell] = mine
        self._steps = steps
        self._fill_obs()
        return self._obs.reshape(GRID_SIZE, GRID_SIZE, 3).copy()

    def _fill_obs(self) -> None:
        obs = self._obs
        obs[:] = 0.0
        for cell, mine in enumerate(self._mines):
            if mine >= 0:
                obs[cell, 0] = MINE / 3.0
                obs[cell, 1] = mine / (NUM_MINE_TYPES - 1)
        obs[self._goal, 0] = GOAL / 3.0
        obs[self._agent, 0] = AGENT / 3.0
        obs[self._agent, 2] = self._direction / 3.0

    def _distance(self, cell: int) -> int:
        r, c = divmod(cell, GRID_SIZE)
        gr, gc = divmod(self._goal, GRID_SIZE)
        return abs(r - gr) + abs(c - gc)

    @staticmethod
    def _neighbour(cell: int, direction: int) -> int:
        """Flat index of the cell next to ``cell`` in ``direction``; -1 off the grid."""
        r, c = divmod(cell, GRID_SIZE)
        dr, dc = DIRECTION_OFFSETS[direction]
        r += dr
        c += dc
        if 0 <= r < GRID_SIZE and 0 <= c < GRID_SIZE:
            return r * GRID_SIZE + c
        return -1

    def _route_bound(self) -> int:
        """Steps to the goal along the vertical-then-horizontal route, digging through.

        Each mine on the route costs at most a turn and two tools before the
        step, so this is an upper bound of the shortest plan (<= 14 + 3 * 13).
        """
        r, c = divmod(self._agent, GRID_SIZE)
        gr, gc = divmod(self._goal, GRID_SIZE)
        cells = []
        step = 1 if gr > r else -1
        cells += [(rr, c) for rr in range(r + step, gr + step, step)] if gr != r else []
        step = 1 if gc > c else -1
        cells += [(gr, cc) for cc in range(c + step, gc + step, step)] if gc != c else []
        bound = len(cells)
        for rr, cc in cells:
            mine = self._mines[rr * GRID_SIZE + cc]
            if mine >= 0:
                bound += 1 + (1 if mine < NUM_BASIC_MINES else 2)
        return bound


def _minmax(x: np.ndarray) -> np.ndarray:
    """Per-column min-max to [0, 1]; constant columns become 0."""
    low = x.min(axis=0)
    span = x.max(axis=0) - low
    span[span == 0] = 1.0
    return (x - low) / span
