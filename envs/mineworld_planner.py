"""Scripted optimal planner for MineWorld.

A* over (agent cell, facing, state of every placed mine) with a scalar cost
``steps * BIG - tool_units`` (a tool unit is one R_Tool or R_Bonus of 0.1), so
it returns the *shortest* plan to the goal -- moves, blocked moves that only
turn, and tool uses all count as steps -- and, among the shortest plans, the
one that collects the most tool/bonus reward. For plans that reach the goal
the shaping terms telescope to R_Step * D_start, so this is the plan of
highest return among the shortest ones.

Note on formula (1): a correct tool use earns R_Tool (+ R_Bonus when it breaks
the mine) = 0.1-0.2 while a step costs only lambda_Goal R_Goal / N_max = 0.09 of
goal reward, so digging extra, off-route mines can add a few hundredths each
to the return. ``optimal_return`` is therefore the return of the best shortest
plan -- the reference for "reaches the goal as fast as possible" -- not a hard
upper bound on the return of any policy.
"""

from __future__ import annotations

import copy
import heapq
from typing import Any, Protocol

from flair_rec.envs.mineworld_rules import (
    BREAK,
    DIRECTION_OFFSETS,
    GRID_SIZE,
    NUM_BASIC_MINES,
    NUM_MINE_TYPES,
)


class MineWorldState(Protocol):
    """What the planner reads of a ``MineWorldEnv`` (its current state; the env's own
    fields, named here so that the planner does not import the env that imports it)."""

    max_steps: int
    steps: int
    tools_for_mine: dict[int, list[tuple[int, int]]]
    _mines: list[int]
    _goal: int
    _agent: int
    _direction: int

    def step(self, action: int) -> tuple[Any, float, bool, bool, dict]: ...

_BIG = 1000  # > any number of tool units (at most 3 per mine, 62 mines)


def _potentials(env: MineWorldState) -> list[int]:
    """Most tool units that can still be earned from a mine of each type."""
    pot = [0] * NUM_MINE_TYPES
    for mine in range(NUM_BASIC_MINES):  # basic: only breakers
        if any(result == BREAK for _, result in env.tools_for_mine[mine]):
            pot[mine] = 2
    for mine in range(NUM_BASIC_MINES, NUM_MINE_TYPES):
        best = 0
        for _, result in env.tools_for_mine[mine]:
            best = max(best, 2 if result == BREAK else 1 + pot[result])
        pot[mine] = best
    return pot


def _search(env: MineWorldState, max_steps: int) -> list[int] | None:
    """Best plan of at most ``max_steps`` steps from the env's current state, or None."""
    n = GRID_SIZE * GRID_SIZE
    grid = env._mines
    mine_cells = [cell for cell in range(n) if grid[cell] >= 0]
    index_of = {cell: i for i, cell in enumerate(mine_cells)}
    start_mines = tuple(grid[cell] for cell in mine_cells)
    goal = env._goal
    gr, gc = divmod(goal, GRID_SIZE)
    pot = _potentials(env)
    # per mine type: list of (action, result), one action per distinct result
    tool_choices: dict[int, list[tuple[int, int]]] = {}
    for mine, tools in env.tools_for_mine.items():
        seen: dict[int, int] = {}
        for action, result in tools:
            seen.setdefault(result, action)
        tool_choices[mine] = [(a, r) for r, a in seen.items()]
    neighbours = []
    for cell in range(n):
        r, c = divmod(cell, GRID_SIZE)
        row = []
        for dr, dc in DIRECTION_OFFSETS:
            rr, cc = r + dr, c + dc
            row.append(rr * GRID_SIZE + cc if 0 <= rr < GRID_SIZE and 0 <= cc < GRID_SIZE else -1)
        neighbours.append(row)

    def heuristic(cell: int, potential: int) -> int:
        r, c = divmod(cell, GRID_SIZE)
        return (abs(r - gr) + abs(c - gc)) * _BIG - potential

    start = (env._agent, env._direction, start_mines)
    start_pot = sum(pot[m] for m in start_mines if m >= 0)
    best_cost = {start: 0}
    parent: dict[tuple, tuple[tuple, int]] = {}
    counter = 0
    heap = [(heuristic(env._agent, start_pot), counter, 0, 0, start_pot, start)]
    while heap:
        _, _, cost, steps, potential, state = heapq.heappop(heap)
        if cost > best_cost[state]:
            continue
        cell, facing, mines = state
        if cell == goal:
            actions = []
            while state in parent:
                state, action = parent[state]
                actions.append(action)
            return actions[::-1]
        if steps >= max_steps:
            continue
        successors = []
        for direction in range(4):
            target = neighbours[cell][direction]
            free = target >= 0 and (target not in index_of or mines[index_of[target]] < 0)
            new_cell = target if free else cell
            if new_cell == cell and direction == facing:
                continue  # a no-op
            successors.append(((new_cell, direction, mines), direction, _BIG, potential))
        target = neighbours[cell][facing]
        if target in index_of:
            i = index_of[target]
            mine = mines[i]
            if mine >= 0:
                for action, result in tool_choices[mine]:
                    new_mines = mines[:i] + (result,) + mines[i + 1 :]
                    units = 2 if result == BREAK else 1
                    new_pot = potential - pot[mine] + (pot[result] if result >= 0 else 0)
                    successors.append(((cell, facing, new_mines), action, _BIG - units, new_pot))
        for new_state, action, edge, new_pot in successors:
            new_cost = cost + edge
            if new_cost < best_cost.get(new_state, 1 << 60):
                best_cost[new_state] = new_cost
                parent[new_state] = (state, action)
                counter += 1
                priority = new_cost + heuristic(new_state[0], new_pot)
                heapq.heappush(heap, (priority, counter, new_cost, steps + 1, new_pot, new_state))
    return None


def plan(env: MineWorldState) -> list[int]:
    """Shortest action sequence from the env's current state to the goal.

    Among the shortest plans, the one with the most tool/bonus reward (so the
    highest return of those). Raises ``ValueError`` when no plan fits in the
    steps left before truncation.
    """
    env = getattr(env, "unwrapped", env)
    steps_left = env.max_steps - env.steps
    actions = _search(env, steps_left)
    if actions is None:
        raise ValueError(f"MineWorld: no plan reaches the goal within {steps_left} steps")
    return actions


def optimal_return(env: MineWorldState) -> float:
    """Return (from the current state) of executing ``plan(env)``, on a copy of the env."""
    env = getattr(env, "unwrapped", env)
    actions = plan(env)
    sim = copy.deepcopy(env)
    total = 0.0
    for action in actions:
        _, reward, terminated, _, _ = sim.step(action)
        total += reward
    assert terminated, "planner's plan did not reach the goal"
    return total
