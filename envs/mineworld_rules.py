"""MineWorld's rules as constants: the grid, the mine types, the moves and formula (1)'s
reward terms; shared by the env (``mineworld``) and its planner (``mineworld_planner``)."""

from __future__ import annotations

GRID_SIZE = 8
NUM_MINE_TYPES = 20
NUM_BASIC_MINES = 10  # ids 0..9 basic, 10..19 complex
NUM_MOVES = 4
MAX_TOOLS = NUM_BASIC_MINES + (NUM_MINE_TYPES - NUM_BASIC_MINES) * (NUM_BASIC_MINES + 1)  # 120

# cell types (observation channel 0, divided by 3)
EMPTY, MINE, GOAL, AGENT = 0, 1, 2, 3
# directions (observation channel 2, divided by 3) == move actions 0..3
UP, DOWN, LEFT, RIGHT = 0, 1, 2, 3
# (row, col) offsets of each direction
DIRECTION_OFFSETS = ((-1, 0), (1, 0), (0, -1), (0, 1))
BREAK = -1  # tool result: the mine becomes an empty cell

# Reward formula (1) of the paper.
R_GOAL = 10.0
R_STEP = 0.1
R_TOOL = 0.1
R_BONUS = 0.1
LAMBDA_GOAL = 0.9
