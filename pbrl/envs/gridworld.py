"""The lava gridworld of the active reward modelling thesis (§6.7-6.8), as a gymnasium env.

A 4×4 grid holds the agent (blue), a goal cell (green) and a lava cell (red), at fixed places. The
agent starts in the top-left corner (row 0, column 0) and the goal is the bottom-left corner (row 3,
column 0), as in the thesis's §6.7 (Figure 6.7a); §6.8 adds a lava cell, "also with a fixed
position, placing it close to the goal cell" (Figure 6.7b), without saying where. Here it is at
row 2, column 1, diagonally next to the goal: of the goal's neighbours, the place where a random
policy's single steps reach the goal and the lava about as often as the thesis reports for its
single-step clips (1.1% and 3.8% of steps here; thesis: ~1% and ~4%)::

    A . . .          rows grow downwards, columns to the right
    . . . .
    . L . .          A agent start, L lava, G goal
    G . . .

Actions (``Discrete(4)``): 0 up, 1 right, 2 down, 3 left; a move into the border leaves the agent
where it is. Reward +1 on entering the goal and -1 on entering the lava, each of which ends the
episode (``terminated``); 0 otherwise. After :data:`MAX_STEPS` steps the episode is truncated.

The observation is the RGB value of every cell, as the thesis has it, flattened row by row to a
float32 vector of 48 values in [0, 1] (``obs.reshape(4, 4, 3)`` is the image), because pbrl's roles
take vector observations. A cell's colour is the sum of what is on it: empty (0, 0, 0), agent
(0, 0, 1), goal (0, 1, 0), lava (1, 0, 0); the agent stands on the goal or the lava only in an
episode's last observation, (0, 1, 1) and (1, 0, 1).

There is no randomness: the episode is a function of the actions alone (the reset seed seeds
``np_random`` and changes nothing else), so a reset seed and the actions re-simulate it.

The thesis counts the env solved at a mean return above :data:`SOLVED_MEAN_RETURN` = 0.95 over
:data:`SOLVED_EPISODES` = 100 episodes (the goal reached in 95 of 100). ``lava=False`` gives its
simplest configuration (Figure 6.7a: no lava cell).

``render_mode="rgb_array"`` draws the grid as a :data:`RENDER_SIZE` × :data:`RENDER_SIZE` uint8
image: empty cells light grey, the goal green, the lava red, grid lines dark grey and the agent a
blue square inset in its cell (so the cell it stands on stays visible around it).

:func:`register` registers ``pbrl/LavaGrid-v0`` (50-step limit) with gymnasium.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

ENV_ID = "pbrl/LavaGrid-v0"
SIZE = 4
MAX_STEPS = 50
SOLVED_MEAN_RETURN = 0.95
SOLVED_EPISODES = 100
START = (0, 0)
GOAL = (SIZE - 1, 0)
LAVA = (SIZE - 2, 1)
UP, RIGHT, DOWN, LEFT = range(4)
MOVES = ((-1, 0), (0, 1), (1, 0), (0, -1))   # (row, column) change of each action

AGENT_RGB = (0.0, 0.0, 1.0)
GOAL_RGB = (0.0, 1.0, 0.0)
LAVA_RGB = (1.0, 0.0, 0.0)
RENDER_SIZE = 160

_CELL_PX = RENDER_SIZE // SIZE
_INSET_PX = _CELL_PX // 5
_EMPTY_PX = (220, 220, 220)
_LINE_PX = (60, 60, 60)


class LavaGridEnv(gym.Env):
    """The 4×4 lava gridworld; see the module's docstring for the layout, rewards and observation."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(self, render_mode: str | None = None, lava: bool = True, max_steps: int = MAX_STEPS):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode {render_mode!r} is not one of {self.metadata['render_modes']} (or None)")
        if max_steps < 1:
            raise ValueError(f"max_steps must be at least 1, not {max_steps}")
        self.render_mode = render_mode
        self.lava = LAVA if lava else None
        self.max_steps = max_steps
        self.observation_space = gym.spaces.Box(0.0, 1.0, (SIZE * SIZE * 3,), np.float32)
        self.action_space = gym.spaces.Discrete(4)
        self._agent = START
        self._steps = 0

    def _obs(self) -> np.ndarray:
        grid = np.zeros((SIZE, SIZE, 3), np.float32)
        grid[GOAL] += GOAL_RGB
        if self.lava is not None:
            grid[self.lava] += LAVA_RGB
        grid[self._agent] += AGENT_RGB
        return grid.reshape(-1)

    def _info(self) -> dict:
        return {"agent": self._agent, "steps": self._steps}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._agent = START
        self._steps = 0
        return self._obs(), self._info()

    def step(self, action):
        if not self.action_space.contains(action):
            raise ValueError(f"action {action!r} is not in {self.action_space} (0 up, 1 right, 2 down, 3 left)")
        dr, dc = MOVES[int(action)]
        r, c = self._agent
        self._agent = (min(SIZE - 1, max(0, r + dr)), min(SIZE - 1, max(0, c + dc)))
        self._steps += 1
        reward, terminated = 0.0, False
        if self._agent == GOAL:
            reward, terminated = 1.0, True
        elif self._agent == self.lava:
            reward, terminated = -1.0, True
        truncated = not terminated and self._steps >= self.max_steps
        return self._obs(), reward, terminated, truncated, self._info()

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        cells = np.empty((SIZE, SIZE, 3), np.uint8)
        cells[:] = _EMPTY_PX
        cells[GOAL] = np.multiply(GOAL_RGB, 255)
        if self.lava is not None:
            cells[self.lava] = np.multiply(LAVA_RGB, 255)
        image = cells.repeat(_CELL_PX, axis=0).repeat(_CELL_PX, axis=1)
        r, c = self._agent
        image[r * _CELL_PX + _INSET_PX:(r + 1) * _CELL_PX - _INSET_PX,
              c * _CELL_PX + _INSET_PX:(c + 1) * _CELL_PX - _INSET_PX] = np.multiply(AGENT_RGB, 255)
        image[::_CELL_PX] = _LINE_PX
        image[:, ::_CELL_PX] = _LINE_PX
        image[-1] = _LINE_PX
        image[:, -1] = _LINE_PX
        return image


def register() -> None:
    """Register ``pbrl/LavaGrid-v0`` with gymnasium (once; later calls do nothing)."""
    if ENV_ID not in gym.registry:
        gym.register(ENV_ID, entry_point="pbrl.envs.gridworld:LavaGridEnv", max_episode_steps=MAX_STEPS)
