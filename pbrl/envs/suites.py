"""The field's benchmark suites as gymnasium envs: DeepMind Control and Meta-World.

``pbrl.envs.make("dmc:walker-walk")`` and ``pbrl.envs.make("metaworld:button-press-v3")`` build
these; every role goes through :mod:`pbrl.envs`, so actor, learner, reward service and page build
the same env. Both expose what the rest of pbrl reads off a gymnasium MuJoCo env: ``model`` and
``data`` (``data.qpos``, ``data.qvel``, ``data.time``), ``set_state(qpos, qvel)``, ``dt`` and
``render()`` returning an RGB array.

DMC (``dmc:DOMAIN-TASK``, the suite's own API): observations are the task's observation dict
flattened in the task's own key order (the order of ``observation_spec()``, fixed per task);
actions are in [−1, 1] and rescaled to the task's bounds; an episode is the suite's 1,000 control
steps, its end is ``truncated`` (the suite's time limit) unless the task ends it with discount 0.
``reset(seed=s)`` reseeds the task's random state, so an episode is reproducible from its seed.
Option: ``action_repeat`` (default 1, as PEBBLE's DMC runs).

Meta-World (``metaworld:TASK-v3``, Meta-World's MT1 constructors): one fixed task, the
``task_index``-th (default 0) of the 50 that ``MT1(task, seed=task_seed)`` (default seed 0) makes,
so object and goal positions are the same in every episode and every role; the goal is observable
(MT1's setting, as in PEBBLE's runs); 500 steps an episode, never ended by success; ``info["success"]``
is recorded per step by the actor and reported by the learner as the eval success rate.
"""

from __future__ import annotations

import numpy as np

import gymnasium as gym

DMC_EPISODE_STEPS = 1000
METAWORLD_EPISODE_STEPS = 500


class DMCEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 50}

    def __init__(self, domain: str, task: str, action_repeat: int = 1, render_mode: str | None = None,
                 width: int = 240, height: int = 240, camera_id: int = 0):
        from dm_control import suite

        if (domain, task) not in suite.ALL_TASKS:
            raise ValueError(f"dmc:{domain}-{task} is not a DeepMind Control suite task; "
                             f"tasks are e.g. dmc:walker-walk, dmc:cheetah-run, dmc:quadruped-walk")
        if not isinstance(action_repeat, int) or action_repeat < 1:
            raise ValueError(f"dmc action_repeat must be a positive integer, not {action_repeat!r}")
        self._env = suite.load(domain, task, task_kwargs={"random": 0})
        self.action_repeat = action_repeat
        self.render_mode, self.width, self.height, self.camera_id = render_mode, width, height, camera_id
        self._obs_keys = list(self._env.observation_spec())
        size = sum(int(np.prod(spec.shape)) for spec in self._env.observation_spec().values())
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (size,), np.float32)
        spec = self._env.action_spec()
        self._low, self._high = spec.minimum.astype(np.float64), spec.maximum.astype(np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, spec.shape, np.float32)
        self.dt = float(self._env.control_timestep()) * action_repeat

    @property
    def physics(self):
        return self._env.physics

    @property
    def model(self):
        return self._env.physics.model

    @property
    def data(self):
        return self._env.physics.data

    def _flat(self, observation) -> np.ndarray:
        return np.concatenate([np.asarray(observation[k], np.float32).reshape(-1)
                               for k in self._obs_keys])

    def reset(self, *, seed: int | None = None, options=None):
        super().reset(seed=seed)
        if seed is not None:
            # dm_control draws the initial state from the task's RandomState; there is no public
            # setter, and reseeding it is what makes an episode reproducible from its seed
            self._env.task._random = np.random.RandomState(seed)
        step = self._env.reset()
        return self._flat(step.observation), {}

    def step(self, action):
        action = np.clip(np.asarray(action, np.float64), -1.0, 1.0)
        scaled = self._low + (action + 1.0) * 0.5 * (self._high - self._low)
        reward = 0.0
        for _ in range(self.action_repeat):
            step = self._env.step(scaled)
            reward += step.reward or 0.0
            if step.last():
                break
        terminated = bool(step.last() and step.discount == 0.0)
        truncated = bool(step.last() and not terminated)
        return self._flat(step.observation), float(reward), terminated, truncated, {}

    def set_state(self, qpos: np.ndarray, qvel: np.ndarray) -> None:
        physics = self._env.physics
        with physics.reset_context():
            physics.data.qpos[:] = qpos
            physics.data.qvel[:] = qvel

    def render(self):
        return self._env.physics.render(self.height, self.width, camera_id=self.camera_id)

    def close(self):
        self._env.physics.free()   # its render contexts, before the interpreter's exit tears EGL down
        self._env.close()


def _metaworld_welds_for_mujoco4() -> None:
    """Meta-World 3.1.1 writes 11 values into a weld's eq_data, which MuJoCo 4 made 12 long (the
    11 it means, then one more): write the 11 and leave the rest. Meta-World pins mujoco 3.3.0,
    pbrl runs 4.0.1 (pyproject says why it is installed without its dependencies)."""
    import mujoco
    from metaworld import sawyer_xyz_env

    base = sawyer_xyz_env.SawyerMocapBase
    if getattr(base, "_pbrl_welds", False):
        return

    def reset_mocap_welds(self) -> None:
        if self.model.nmocap > 0 and self.model.eq_data is not None:
            for i in range(self.model.eq_data.shape[0]):
                if self.model.eq_type[i] == mujoco.mjtEq.mjEQ_WELD:
                    self.model.eq_data[i, :11] = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 5.0]

    base.reset_mocap_welds = reset_mocap_welds
    base._pbrl_welds = True


def make_metaworld(task: str, task_index: int = 0, task_seed: int = 0, render_mode: str | None = None,
                   width: int = 240, height: int = 240, camera_name: str = "corner") -> gym.Env:
    try:
        import metaworld
    except ImportError:
        raise ValueError("Meta-World is not installed: pip install --no-deps metaworld==3.1.1 "
                         "(the README's install line does it)") from None
    _metaworld_welds_for_mujoco4()
    if task not in metaworld.MT1.ENV_NAMES:
        raise ValueError(f"metaworld:{task} is not a Meta-World v3 task; tasks are e.g. "
                         "metaworld:button-press-v3, metaworld:drawer-open-v3, metaworld:door-open-v3")
    if not isinstance(task_index, int) or not 0 <= task_index < 50:
        raise ValueError(f"metaworld task_index must be an integer in [0, 50), not {task_index!r}")
    benchmark = metaworld.MT1(task, seed=task_seed)
    env = benchmark.train_classes[task](render_mode=render_mode, camera_name=camera_name,
                                        width=width, height=height)
    env.set_task(benchmark.train_tasks[task_index])
    env.max_path_length = METAWORLD_EPISODE_STEPS
    return env


class FlattenDictObservation(gym.ObservationWrapper):
    """A Dict observation as one float32 vector, entries in sorted key order (see the module doc)."""

    def __init__(self, env):
        super().__init__(env)
        space = env.observation_space
        self.parts = []
        lows, highs = [], []
        for name in sorted(space.spaces):
            sub = space.spaces[name]
            if isinstance(sub, gym.spaces.Box):
                self.parts.append((name, None))
                lows.append(np.broadcast_to(sub.low, sub.shape).reshape(-1).astype(np.float32))
                highs.append(np.broadcast_to(sub.high, sub.shape).reshape(-1).astype(np.float32))
            elif isinstance(sub, gym.spaces.Discrete):
                self.parts.append((name, sub))
                lows.append(np.zeros(int(sub.n), np.float32))
                highs.append(np.ones(int(sub.n), np.float32))
        if not self.parts:
            raise ValueError(f"observation space {space} has no Box or Discrete entry to flatten")
        self.observation_space = gym.spaces.Box(np.concatenate(lows), np.concatenate(highs),
                                                dtype=np.float32)

    def observation(self, observation):
        out = []
        for name, discrete in self.parts:
            if discrete is None:
                out.append(np.asarray(observation[name], np.float32).reshape(-1))
            else:
                onehot = np.zeros(int(discrete.n), np.float32)
                onehot[int(observation[name]) - int(discrete.start)] = 1.0
                out.append(onehot)
        return np.concatenate(out)
