"""MineWorld (paper Appendix A.1): one test per rule, representations, planner."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from flair_rec.envs.mineworld import (
    BREAK,
    DOWN,
    LEFT,
    MAX_TOOLS,
    NUM_BASIC_MINES,
    RIGHT,
    UP,
    MineWorldEnv,
    breakable_mines,
    build_toolset,
)
from flair_rec.envs.mineworld_planner import optimal_return, plan
from flair_rec.errors import ConfigError


def tool_action(env: MineWorldEnv, mine: int, result: int | None = None) -> int:
    """Action of the first tool for ``mine`` (with ``result`` if given)."""
    for action, tool_result in env.tools_for_mine[mine]:
        if result is None or tool_result == result:
            return action
    raise LookupError(f"no tool for mine {mine} with result {result}")


def converting_mine(env: MineWorldEnv) -> tuple[int, int]:
    """A complex mine and the basic type some tool turns it into."""
    for mine in range(NUM_BASIC_MINES, 20):
        for _, result in env.tools_for_mine[mine]:
            if result != BREAK:
                return mine, result
    raise LookupError("no converting tool")


@pytest.fixture
def env() -> MineWorldEnv:
    env = MineWorldEnv()
    env.reset(seed=0)
    return env


# ------------------------------------------------------------------ tool set
@pytest.mark.parametrize("num_tools", [1, 3, 10, 15, 20, 100, MAX_TOOLS])
def test_toolset_rules(num_tools: int) -> None:
    tools = build_toolset(num_tools)
    assert len(tools) == num_tools
    assert len(set(tools)) == num_tools  # no duplicate (mine, result)
    for tool in tools:
        if tool.mine < NUM_BASIC_MINES:
            assert tool.result == BREAK  # basic tools only break
        else:
            assert tool.result == BREAK or 0 <= tool.result < NUM_BASIC_MINES  # never complex
    breaking_basic = {t.mine for t in tools if t.mine < NUM_BASIC_MINES}
    for mine in breakable_mines(tools):  # one or two tools remove every placeable mine
        ok = any(
            t.mine == mine and (t.result == BREAK or t.result in breaking_basic) for t in tools
        )
        assert ok


def test_full_and_small_toolsets() -> None:
    assert breakable_mines(build_toolset(100)) == list(range(20))
    assert breakable_mines(build_toolset(10)) == [0, 1, 2, 3, 4, 10, 11, 12, 13, 14]
    assert MineWorldEnv(num_tools=10).action_space.n == 14
    assert MineWorldEnv().action_space.n == 104


def test_small_variant_places_only_breakable_mines() -> None:
    env = MineWorldEnv(num_tools=10)
    seen = set()
    for seed in range(30):
        env.reset(seed=seed)
        grid = env.mine_grid()
        seen |= set(grid[grid >= 0].tolist())
    assert seen == set(env.placeable_mines)


@pytest.mark.parametrize(
    "kwargs", [{"num_tools": 0}, {"num_tools": 121}, {"num_mines": 63}, {"action_noise": -1.0},
               {"layout_seed": -1}, {"layout_seed": 1.5}]
)
def test_bad_arguments(kwargs: dict) -> None:
    with pytest.raises(ConfigError, match="MineWorld"):
        MineWorldEnv(**kwargs)


# ------------------------------------------------------------- observation
def test_observation_encoding(env: MineWorldEnv) -> None:
    obs = env.set_state(agent=(2, 3), goal=(7, 7), direction=LEFT, mines={(5, 5): 19, (0, 0): 0})
    assert obs.shape == (8, 8, 3) and obs.dtype == np.float32
    np.testing.assert_allclose(obs[2, 3], [1.0, 0.0, 2 / 3], rtol=1e-6)  # agent, facing left
    np.testing.assert_allclose(obs[7, 7], [2 / 3, 0.0, 0.0], rtol=1e-6)  # goal
    np.testing.assert_allclose(obs[5, 5], [1 / 3, 1.0, 0.0], rtol=1e-6)  # mine 19
    np.testing.assert_allclose(obs[0, 0], [1 / 3, 0.0, 0.0], rtol=1e-6)  # mine 0
    assert np.count_nonzero(obs.sum(axis=2)) == 4  # all other cells empty
    assert obs in env.observation_space


def test_reset_draws_layout(env: MineWorldEnv) -> None:
    obs, info = env.reset(seed=5)
    assert (obs[..., 0] == 1.0).sum() == 1 and (np.isclose(obs[..., 0], 2 / 3)).sum() == 1
    assert (np.isclose(obs[..., 0], 1 / 3)).sum() == env.num_mines
    assert info["distance"] == env._distance(env._agent)
    layouts = {env.reset(seed=s)[0].tobytes() for s in range(10)}
    assert len(layouts) == 10
    a, _ = env.reset(seed=3)
    b, _ = MineWorldEnv().reset(seed=3)
    np.testing.assert_array_equal(a, b)


def test_mine_types_redrawn_at_reset() -> None:
    env = MineWorldEnv(num_mines=40)
    env.reset(seed=1)
    first = env.mine_grid()
    env.reset()
    second = env.mine_grid()
    assert not np.array_equal(first, second)



def test_layout_seed_fixes_cells_and_redraws_types() -> None:
    env = MineWorldEnv(num_mines=40, layout_seed=7)
    grids, cells = [], set()
    for seed in range(6):
        env.reset(seed=seed)
        grids.append(env.mine_grid())
        cells.add((env.agent_cell, env.goal_cell, tuple(np.flatnonzero(grids[-1] >= 0))))
    assert len(cells) == 1  # agent, goal and mine cells kept across resets
    assert len(next(iter(cells))[2]) == 40
    assert len({g.tobytes() for g in grids}) == 6  # mine types re-drawn at every reset
    other = MineWorldEnv(num_mines=40, layout_seed=8)
    other.reset(seed=0)
    assert (other.agent_cell, other.goal_cell) != next(iter(cells))[:2] or not np.array_equal(
        other.mine_grid() >= 0, grids[0] >= 0)
    # the default still draws new cells at every reset
    free = MineWorldEnv(num_mines=40)
    assert len({free.reset(seed=s)[0][..., 0].tobytes() for s in range(6)}) == 6


# ------------------------------------------------------------------- moves
def test_free_move_steps_and_turns(env: MineWorldEnv) -> None:
    env.set_state(agent=(4, 4), goal=(0, 4), direction=DOWN, mines={})
    obs, reward, terminated, truncated, info = env.step(UP)
    assert env.agent_cell == (3, 4) and env.direction == UP
    assert obs[3, 4, 0] == 1.0 and obs[4, 4].sum() == 0.0
    assert info["reward_step"] == pytest.approx(0.1)  # closer by one
    obs, reward, *_, info = env.step(RIGHT)
    assert env.agent_cell == (3, 5)
    assert info["reward_step"] == pytest.approx(-0.1) and reward == pytest.approx(-0.1)


def test_blocked_by_mine_still_turns(env: MineWorldEnv) -> None:
    env.set_state(agent=(4, 4), goal=(0, 0), direction=UP, mines={(4, 5): 3})
    obs, reward, *_, info = env.step(RIGHT)
    assert env.agent_cell == (4, 4) and env.direction == RIGHT
    assert obs[4, 4, 2] == pytest.approx(1.0)  # direction right = 3 / 3
    assert obs[4, 5, 0] == pytest.approx(1 / 3)  # the mine is still there
    assert reward == 0.0 and info["reward_step"] == 0.0


def test_blocked_by_border_still_turns(env: MineWorldEnv) -> None:
    env.set_state(agent=(0, 0), goal=(7, 7), direction=DOWN, mines={})
    obs, *_ = env.step(UP)
    assert env.agent_cell == (0, 0) and env.direction == UP
    assert obs[0, 0, 2] == 0.0
    env.step(LEFT)
    assert env.agent_cell == (0, 0) and env.direction == LEFT


# ------------------------------------------------------------------- tools
def test_right_tool_breaks_basic_mine(env: MineWorldEnv) -> None:
    env.set_state(agent=(3, 3), goal=(7, 7), direction=RIGHT, mines={(3, 4): 2})
    obs, reward, terminated, _, info = env.step(tool_action(env, 2))
    assert env.mine_grid()[3, 4] == -1 and obs[3, 4].sum() == 0.0
    assert info["reward_tool"] == pytest.approx(0.1) and info["reward_bonus"] == pytest.approx(0.1)
    assert reward == pytest.approx(0.2) and not terminated
    env.step(RIGHT)  # the cell is free now
    assert env.agent_cell == (3, 4)


def test_wrong_tool_does_nothing(env: MineWorldEnv) -> None:
    env.set_state(agent=(3, 3), goal=(7, 7), direction=RIGHT, mines={(3, 4): 2})
    before = env.mine_grid()
    obs, reward, *_, info = env.step(tool_action(env, 3))
    np.testing.assert_array_equal(env.mine_grid(), before)
    assert reward == 0.0 and info["reward_tool"] == 0.0 and info["reward_bonus"] == 0.0
    assert env.steps == 1  # it still costs a step


def test_tool_applies_only_to_faced_cell(env: MineWorldEnv) -> None:
    env.set_state(agent=(3, 3), goal=(7, 7), direction=UP, mines={(3, 4): 2})
    _, reward, *_ = env.step(tool_action(env, 2))
    assert env.mine_grid()[3, 4] == 2 and reward == 0.0
    env.set_state(agent=(0, 3), goal=(7, 7), direction=UP, mines={})
    _, reward, *_ = env.step(tool_action(env, 2))  # facing the border
    assert reward == 0.0


def test_complex_tool_turns_mine_into_basic_then_breaks(env: MineWorldEnv) -> None:
    mine, basic = converting_mine(env)
    env.set_state(agent=(3, 3), goal=(7, 7), direction=DOWN, mines={(4, 3): mine})
    assert tool_action(env, basic) != tool_action(env, mine, basic)
    _, _, _, _, info = env.step(tool_action(env, basic))  # basic tool on the complex mine
    assert info["reward_tool"] == 0.0 and env.mine_grid()[4, 3] == mine
    obs, reward, *_, info = env.step(tool_action(env, mine, basic))
    assert env.mine_grid()[4, 3] == basic
    assert obs[4, 3, 0] == pytest.approx(1 / 3) and obs[4, 3, 1] == pytest.approx(basic / 19)
    assert info["reward_tool"] == pytest.approx(0.1) and info["reward_bonus"] == 0.0
    _, reward, *_, info = env.step(tool_action(env, basic))
    assert env.mine_grid()[4, 3] == -1 and reward == pytest.approx(0.2)


def test_complex_tool_breaks_complex_mine(env: MineWorldEnv) -> None:
    env.set_state(agent=(3, 3), goal=(7, 7), direction=LEFT, mines={(3, 2): 10})
    _, reward, *_, info = env.step(tool_action(env, 10, BREAK))
    assert env.mine_grid()[3, 2] == -1
    assert info["reward_tool"] == pytest.approx(0.1) and info["reward_bonus"] == pytest.approx(0.1)


def test_complex_tool_on_basic_mine_does_nothing(env: MineWorldEnv) -> None:
    env.set_state(agent=(3, 3), goal=(7, 7), direction=LEFT, mines={(3, 2): 1})
    _, reward, *_ = env.step(tool_action(env, 11))
    assert env.mine_grid()[3, 2] == 1 and reward == 0.0


# ---------------------------------------------------------- goal, episode end
@pytest.mark.parametrize("steps_before", [0, 9, 49])
def test_goal_terminates_with_discounted_reward(env: MineWorldEnv, steps_before: int) -> None:
    env.set_state(agent=(5, 5), goal=(5, 6), direction=UP, mines={}, steps=steps_before)
    obs, reward, terminated, truncated, info = env.step(RIGHT)
    n = steps_before + 1
    assert terminated and not truncated
    assert info["reward_goal"] == pytest.approx(10.0 * (1 - 0.9 * n / 100))
    assert info["reward_step"] == pytest.approx(0.1)
    assert reward == pytest.approx(info["reward_goal"] + 0.1)
    assert obs[5, 6, 0] == 1.0


def test_truncated_after_max_steps() -> None:
    env = MineWorldEnv()
    env.reset(seed=0)
    env.set_state(agent=(0, 0), goal=(7, 7), direction=UP, mines={})
    for t in range(100):
        _, _, terminated, truncated, _ = env.step(UP)  # always blocked by the border
        assert not terminated
        assert truncated == (t == 99)


def test_reward_is_sum_of_terms() -> None:
    env = MineWorldEnv()
    env.reset(seed=11)
    rng = np.random.default_rng(0)
    for _ in range(300):
        _, reward, terminated, truncated, info = env.step(int(rng.integers(env.num_actions)))
        parts = info["reward_goal"] + info["reward_step"] + info["reward_tool"]
        assert reward == pytest.approx(parts + info["reward_bonus"])
        if terminated or truncated:
            env.reset()


# --------------------------------------------------------- representations
@pytest.mark.parametrize("num_tools,dim", [(100, 4), (10, 4), (100, 30), (10, 30)])
def test_representations_shape_and_range(num_tools: int, dim: int) -> None:
    reps = MineWorldEnv(num_tools=num_tools, representation_dim=dim).action_representations
    assert reps.shape == (4 + num_tools, dim) and reps.dtype == np.float32
    assert reps.min() == 0.0 and reps.max() == 1.0
    assert len(np.unique(reps, axis=0)) == 4 + num_tools


def test_noise_free_representations_are_the_hand_made_vectors() -> None:
    env = MineWorldEnv(action_noise=0.0)
    reps = env.action_representations
    np.testing.assert_allclose(reps[RIGHT], [0, 0.25, 0, 0])
    np.testing.assert_allclose(reps[UP], [0, 1.0, 0, 0])
    for t, tool in enumerate(env.tools):
        result = 10 if tool.result == BREAK else tool.result
        np.testing.assert_allclose(reps[4 + t], [1, 0, tool.mine / 19, result / 10], rtol=1e-6)


def test_noise_is_fixed_by_seed_and_scales() -> None:
    a = MineWorldEnv(representation_seed=1).action_representations
    b = MineWorldEnv(representation_seed=1).action_representations
    c = MineWorldEnv(representation_seed=2).action_representations
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    clean = MineWorldEnv(action_noise=0.0).action_representations
    small = np.abs(MineWorldEnv(action_noise=0.01).action_representations - clean).mean()
    large = np.abs(MineWorldEnv(action_noise=0.2).action_representations - clean).mean()
    assert small < large
    env = MineWorldEnv()
    env.reset(seed=3)
    np.testing.assert_array_equal(env.action_representations, MineWorldEnv().action_representations)


# ----------------------------------------------------------------- planner
def test_planner_digs_when_shorter(env: MineWorldEnv) -> None:
    env.set_state(agent=(0, 0), goal=(0, 2), direction=RIGHT, mines={(0, 1): 4})
    actions = plan(env)
    assert actions == [tool_action(env, 4), RIGHT, RIGHT]  # 3 steps; going round takes 4


def test_planner_walks_round_when_shorter() -> None:
    env = MineWorldEnv(num_tools=10)
    env.reset(seed=0)
    assert [r for _, r in env.tools_for_mine[11]] == [1]  # 11 needs two tools: -> 1 -> break
    env.set_state(agent=(0, 0), goal=(0, 2), direction=DOWN, mines={(0, 1): 11})
    actions = plan(env)
    assert actions == [DOWN, RIGHT, RIGHT, UP]  # turn + 2 tools + 2 steps = 5 > going round = 4


def test_planner_prefers_reward_among_shortest(env: MineWorldEnv) -> None:
    # digging (1 tool) and walking round both take 4 steps here; digging earns 0.2 more
    env.set_state(agent=(0, 0), goal=(0, 2), direction=UP, mines={(0, 1): 4})
    actions = plan(env)
    assert len(actions) == 4 and tool_action(env, 4) in actions
    assert optimal_return(env) == pytest.approx(10 * (1 - 0.9 * 4 / 100) + 0.2 + 0.2)


def test_planner_solves_100_seeded_resets() -> None:
    env = MineWorldEnv()
    used_tools = 0
    for seed in range(100):
        env.reset(seed=seed)
        expected = optimal_return(env)
        actions = plan(env)
        assert len(actions) <= 100
        total = 0.0
        for i, action in enumerate(actions):
            _, reward, terminated, truncated, _ = env.step(action)
            total += reward
            assert terminated == (i == len(actions) - 1) and not truncated
        assert total == pytest.approx(expected)
        used_tools += any(a >= 4 for a in actions)
    assert used_tools >= 30  # mines block the shortest way often


def test_planner_small_variant() -> None:
    env = MineWorldEnv(num_tools=10)
    for seed in range(20):
        env.reset(seed=seed)
        for action in plan(env):
            _, _, terminated, _, _ = env.step(action)
        assert terminated


def test_planner_never_beaten_by_random_shortest_search() -> None:
    # random rollouts that reach the goal never need fewer steps than the plan
    env = MineWorldEnv(num_mines=15)
    rng = np.random.default_rng(0)
    for seed in range(5):
        env.reset(seed=seed)
        best = len(plan(env))
        start = pickle.dumps(env)
        for _ in range(200):
            sim = pickle.loads(start)
            for n in range(1, best):
                _, _, terminated, _, _ = sim.step(int(rng.integers(env.num_actions)))
                assert not terminated, f"seed {seed}: random run reached goal in {n} < {best}"


def test_tiny_step_limit_redraws_until_solvable() -> None:
    env = MineWorldEnv(max_steps=3, num_mines=10)
    for seed in range(10):
        env.reset(seed=seed)
        assert len(plan(env)) <= 3


# ---------------------------------------- gym contract (check_env: tests/test_envs.py)
def test_pickle_continues_identically() -> None:
    env = MineWorldEnv()
    env.reset(seed=2)
    for action in (0, 5, 3, 1):
        env.step(action)
    copy = pickle.loads(pickle.dumps(env))
    rng = np.random.default_rng(1)
    for _ in range(50):
        action = int(rng.integers(env.num_actions))
        a, b = env.step(action), copy.step(action)
        np.testing.assert_array_equal(a[0], b[0])
        assert a[1:4] == b[1:4]
        if a[2] or a[3]:
            np.testing.assert_array_equal(env.reset()[0], copy.reset()[0])
