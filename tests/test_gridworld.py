"""The thesis's lava gridworld: dynamics, observation colours, rendering, determinism, the checker.

The references here are written out by hand from the thesis's layout (start top-left, goal
bottom-left, lava at row 2, column 1), not read from the module's constants."""

from __future__ import annotations

import collections
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from pbrl.envs import gridworld
from pbrl.envs.gridworld import LavaGridEnv

UP, RIGHT, DOWN, LEFT = 0, 1, 2, 3
START, GOAL, LAVA = (0, 0), (3, 0), (2, 1)


def run(env, actions, seed=0):
    """(observations incl. the reset one, rewards, terminated flags, truncated flags)."""
    obs, _ = env.reset(seed=seed)
    out = ([obs], [], [], [])
    for a in actions:
        obs, r, term, trunc, _ = env.step(a)
        for lst, v in zip(out, (obs, r, term, trunc)):
            lst.append(v)
        if term or trunc:
            break
    return out


def image(agent, goal=GOAL, lava=LAVA):
    """The expected observation as a 4×4×3 image: each cell the sum of the colours on it."""
    img = np.zeros((4, 4, 3), np.float32)
    img[goal] += (0, 1, 0)
    if lava is not None:
        img[lava] += (1, 0, 0)
    img[agent] += (0, 0, 1)
    return img


def shortest_path(lava=LAVA):
    """Breadth-first search on the grid, off the lava: the actions of a shortest start→goal path."""
    moves = {UP: (-1, 0), RIGHT: (0, 1), DOWN: (1, 0), LEFT: (0, -1)}
    back = {START: None}
    todo = collections.deque([START])
    while todo:
        cell = todo.popleft()
        if cell == GOAL:
            break
        for a, (dr, dc) in moves.items():
            nxt = (cell[0] + dr, cell[1] + dc)
            if 0 <= nxt[0] < 4 and 0 <= nxt[1] < 4 and nxt != lava and nxt not in back:
                back[nxt] = (cell, a)
                todo.append(nxt)
    path, cell = [], GOAL
    while back[cell] is not None:
        cell, a = back[cell]
        path.append(a)
    return path[::-1]


def test_register_makes_the_id_with_a_50_step_limit():
    gridworld.register()
    gridworld.register()   # a second call is harmless
    env = gym.make("pbrl/LavaGrid-v0")
    assert env.spec.max_episode_steps == 50
    assert env.observation_space == gym.spaces.Box(0.0, 1.0, (48,), np.float32)
    assert env.action_space == gym.spaces.Discrete(4)
    env.close()


def test_walls_keep_the_agent_in_place():
    env = LavaGridEnv()
    obs, rewards, term, trunc = run(env, [UP, LEFT, UP])
    for o in obs:
        np.testing.assert_array_equal(o.reshape(4, 4, 3), image(START))
    assert rewards == [0.0] * 3 and not any(term) and not any(trunc)
    # along the right border and the bottom: RIGHT x4 stays in column 3, DOWN x4 in row 3
    obs, rewards, *_ = run(env, [RIGHT] * 5 + [DOWN] * 5)
    np.testing.assert_array_equal(obs[4].reshape(4, 4, 3), image((0, 3)))
    np.testing.assert_array_equal(obs[5].reshape(4, 4, 3), image((0, 3)))
    np.testing.assert_array_equal(obs[-1].reshape(4, 4, 3), image((3, 3)))
    assert sum(rewards) == 0


def test_the_goal_gives_plus_one_and_ends_the_episode():
    env = LavaGridEnv()
    obs, rewards, term, trunc = run(env, [DOWN, DOWN, DOWN, DOWN])
    assert rewards == [0.0, 0.0, 1.0] and term == [False, False, True] and not any(trunc)
    np.testing.assert_array_equal(obs[-1].reshape(4, 4, 3)[GOAL], [0, 1, 1])   # agent on the goal


def test_the_lava_gives_minus_one_and_ends_the_episode():
    env = LavaGridEnv()
    obs, rewards, term, _ = run(env, [RIGHT, DOWN, DOWN, DOWN])
    assert rewards == [0.0, 0.0, -1.0] and term == [False, False, True]
    np.testing.assert_array_equal(obs[-1].reshape(4, 4, 3)[LAVA], [1, 0, 1])
    # without lava the same cell is walkable
    _, rewards, term, _ = run(LavaGridEnv(lava=False), [RIGHT, DOWN, DOWN, DOWN])
    assert rewards == [0.0, 0.0, 0.0, 0.0] and not any(term)


@pytest.mark.parametrize("make", [LavaGridEnv, lambda: (gridworld.register(), gym.make("pbrl/LavaGrid-v0"))[1]])
def test_an_episode_is_truncated_at_50_steps(make):
    env = make()
    _, rewards, term, trunc = run(env, [UP] * 60)
    assert len(rewards) == 50 and trunc[-1] and not any(trunc[:-1]) and not any(term)


def test_the_shortest_path_scores_one_and_solves_it_a_random_policy_does_not():
    path = shortest_path()
    assert path == [DOWN, DOWN, DOWN]
    env = LavaGridEnv()
    returns = [sum(run(env, path, seed=s)[1]) for s in range(gridworld.SOLVED_EPISODES)]
    assert np.mean(returns) == 1.0 > gridworld.SOLVED_MEAN_RETURN == 0.95
    rng = np.random.default_rng(0)
    random_returns = [sum(run(env, rng.integers(0, 4, 50), seed=s)[1]) for s in range(100)]
    assert np.mean(random_returns) < gridworld.SOLVED_MEAN_RETURN - 0.5


def test_the_observation_is_each_cells_rgb_flattened_row_by_row():
    env = LavaGridEnv()
    obs, _ = env.reset(seed=3)
    assert obs.shape == (48,) and obs.dtype == np.float32
    np.testing.assert_array_equal(obs[0:3], [0, 0, 1])              # (0, 0): agent, blue
    np.testing.assert_array_equal(obs[(2 * 4 + 1) * 3:][:3], [1, 0, 0])  # (2, 1): lava, red
    np.testing.assert_array_equal(obs[(3 * 4 + 0) * 3:][:3], [0, 1, 0])  # (3, 0): goal, green
    assert obs.sum() == 3.0   # every other cell black
    obs, *_ = env.step(RIGHT)
    np.testing.assert_array_equal(obs.reshape(4, 4, 3), image((0, 1)))
    no_lava, _ = LavaGridEnv(lava=False).reset()
    np.testing.assert_array_equal(no_lava.reshape(4, 4, 3), image(START, lava=None))


def test_rgb_array_renders_an_upscaled_grid_with_the_agent_inset():
    env = LavaGridEnv(render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (160, 160, 3) and frame.dtype == np.uint8
    cell = 40

    def centre(rc):
        return frame[rc[0] * cell + cell // 2, rc[1] * cell + cell // 2].tolist()

    def rim(rc):   # inside the cell, off its grid line, outside the agent's inset square
        return frame[rc[0] * cell + 3, rc[1] * cell + 3].tolist()

    assert centre(START) == [0, 0, 255] and rim(START) != [0, 0, 255]
    assert centre(GOAL) == [0, 255, 0] and centre(LAVA) == [255, 0, 0]
    assert centre((1, 2)) == rim((1, 2)) and centre((1, 2)) not in ([0, 0, 255], [0, 255, 0], [255, 0, 0])
    env.step(DOWN)
    env.step(DOWN)
    after = env.render()
    assert after[2 * cell + 20, 20].tolist() == [0, 0, 255] and after[20, 20].tolist() == rim((1, 2))
    env.step(DOWN)   # onto the goal: the agent's square on green
    last = env.render()
    assert last[3 * cell + 20, 20].tolist() == [0, 0, 255] and last[3 * cell + 3, 3].tolist() == [0, 255, 0]
    assert LavaGridEnv().render() is None
    with pytest.raises(ValueError, match="render_mode 'human'"):
        LavaGridEnv(render_mode="human")


def test_the_episode_is_a_function_of_the_reset_seed_and_actions():
    actions = np.random.default_rng(1).integers(0, 4, 50)
    a = run(LavaGridEnv(), actions, seed=11)
    b = run(LavaGridEnv(), actions, seed=11)
    np.testing.assert_array_equal(np.stack(a[0]), np.stack(b[0]))
    assert a[1:] == b[1:]
    other = np.random.default_rng(2).integers(0, 4, 50)
    c = run(LavaGridEnv(), other, seed=11)
    assert len(c[0]) != len(a[0]) or not np.array_equal(np.stack(c[0]), np.stack(a[0]))


def test_bad_actions_are_refused_by_name():
    env = LavaGridEnv()
    env.reset()
    with pytest.raises(ValueError, match="0 up, 1 right"):
        env.step(4)


def test_gymnasiums_env_checker_passes_without_warnings():
    gridworld.register()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        # through gym.make: the checker tests the other render modes only of an env with a spec
        for kwargs in ({}, {"render_mode": "rgb_array"}, {"lava": False}):
            check_env(gym.make("pbrl/LavaGrid-v0", **kwargs).unwrapped)
