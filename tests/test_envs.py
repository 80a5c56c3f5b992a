"""Env specs: every kind of env builds the same in every role, and a logged step can be replayed.

The references are independent of pbrl.envs: dm_control's own suite.load, Meta-World's own MT1
constructors and scripted expert, gymnasium.make, and observations the actor's code logged."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from tensordict import TensorDict

from actors.actor import _EnvTrack, mujoco_state
from deploy.local import LocalConfig, build_parser, env_from_flags, resolve
from learner.evaluator import evaluate
from conftest import REPO
from pbrl import envs
from pbrl.config import ConfigError
from pbrl.bus import schema as S
from pbrl.bus import validate as V
from pbrl.log.reader import LogReader

KINDS = ["Hopper-v5", "dmc:walker-walk", "metaworld:button-press-v3", "MiniGrid-LavaGapS5-v0",
         "pbrl/LavaGrid-v0", "CartPole-v1",
         envs.key({"id": "Pendulum-v1", "kwargs": {"g": 9.0},
                   "wrappers": [{"TimeLimit": {"max_episode_steps": 50}}]})]


def record(key: str, steps: int, seed: int = 5):
    """Steps logged by the actor's own episode bookkeeping: obs, action, physics state, seed."""
    track = _EnvTrack(envs.make(key), 0, seed)
    rows = []
    for _ in range(steps):
        state = mujoco_state(track.env)
        action = track.env.action_space.sample()
        obs = track.obs
        next_obs, _, terminated, truncated, _ = track.env.step(action)
        rows.append((obs, action, state, track.reset_seed, next_obs))
        if terminated or truncated:
            break
        track.obs = next_obs
    track.env.close()
    return rows


@pytest.mark.parametrize("key", KINDS)
def test_every_role_builds_the_same_env(key):
    """The actor and learner make the env plainly, the page with rgb_array rendering, the reward
    service through EnvSpec.of: one spec, one set of sizes."""
    plain, rendering = envs.make(key), envs.make(key, render_mode="rgb_array")
    specs = {V.EnvSpec.of_env(plain, key), V.EnvSpec.of_env(rendering, key), V.EnvSpec.of(key)}
    assert len(specs) == 1
    spec = specs.pop()
    assert spec.env_id == key and V.check_env_id(key, "queries/next") == key
    obs, _ = plain.reset(seed=0)
    assert obs.shape == spec.obs_shape
    rendering.reset(seed=0)
    frame = rendering.render()
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.std() > 0
    plain.close(), rendering.close()


def test_dmc_matches_the_suite_and_replays_from_physics_state():
    from dm_control import suite

    env = envs.make("dmc:cheetah-run")
    reference = suite.load("cheetah", "run", task_kwargs={"random": 0})
    spec = reference.action_spec()
    assert env.action_space.shape == spec.shape and env.action_space.low.min() == -1.0
    step = reference.reset()
    expected = np.concatenate([np.asarray(v, np.float32).reshape(-1) for v in step.observation.values()])
    assert env.observation_space.shape == expected.shape
    # an episode is the suite's 1,000 steps and ends truncated; the same seed gives the same start
    first, _ = env.reset(seed=3)
    again, _ = env.reset(seed=3)
    np.testing.assert_array_equal(first, again)
    rows = record("dmc:cheetah-run", 1000)
    assert len(rows) == 1000
    replay = envs.make("dmc:cheetah-run")
    replay.reset(seed=0)
    physics = envs.physics(replay)
    for obs, action, (qpos, qvel, _), _, next_obs in rows[::97]:
        physics.set_state(qpos, qvel)
        replayed, *_ = replay.step(action)
        np.testing.assert_allclose(replayed, next_obs, rtol=1e-4, atol=1e-4)


def test_metaworld_is_a_fixed_task_replayed_from_physics_state_and_success_reaches_eval():
    import metaworld
    from metaworld.policies import SawyerButtonPressV3Policy

    env = envs.make("metaworld:button-press-v3")
    reference = metaworld.MT1("button-press-v3", seed=0)
    ref_env = reference.train_classes["button-press-v3"]()
    ref_env.set_task(reference.train_tasks[0])
    # the same fixed task in every episode and every role: the same first observation
    np.testing.assert_allclose(env.reset(seed=1)[0], ref_env.reset(seed=1)[0])
    np.testing.assert_allclose(env.reset(seed=2)[0], ref_env.reset(seed=2)[0])
    rows = record("metaworld:button-press-v3", 60)
    replay = envs.make("metaworld:button-press-v3")
    replay.reset(seed=0)
    base = replay.unwrapped
    for obs, action, (qpos, qvel, _), _, next_obs in rows[5::11]:
        # the hand follows a mocap body that is not in qpos/qvel, so a step from the state is not
        # the logged step; the state itself is what a clip renders: the hand and object positions
        # it gives are the logged observation's (its first 18 values: this frame's part)
        base.set_state(qpos, qvel)
        np.testing.assert_allclose(base._get_curr_obs_combined_no_goal(), obs[:18], atol=1e-6)

    expert = SawyerButtonPressV3Policy()

    def expert_policy(td: TensorDict) -> TensorDict:
        actions = np.stack([expert.get_action(o) for o in td["observation"].numpy()])
        return TensorDict({"action": np.clip(actions, -1, 1).astype(np.float32),
                           "action_log_prob": np.zeros(len(actions), np.float32)},
                          batch_size=td.batch_size)

    _, _, success = evaluate(expert_policy, "metaworld:button-press-v3", 2, seed=0)
    _, _, random_success = evaluate(None, "metaworld:button-press-v3", 2, seed=0)
    assert success == 1.0 and random_success == 0.0
    _, _, none = evaluate(None, "Pendulum-v1", 1, seed=0)
    assert none is None


@pytest.mark.parametrize("key", ["CartPole-v1", "MiniGrid-LavaGapS5-v0", "pbrl/LavaGrid-v0"])
def test_envs_without_physics_state_replay_from_reset_seed_and_actions(key):
    rows = record(key, 40)
    env = gym.make(key) if key == "CartPole-v1" else envs.make(key)
    obs, _ = env.reset(seed=rows[0][3])
    for logged_obs, action, state, seed, _ in rows:
        assert state is None and seed == rows[0][3]
        np.testing.assert_allclose(obs, logged_obs)
        obs, *_ = env.step(action)


def test_dict_observations_flatten_in_sorted_key_order():
    class DictEnv(gym.Env):
        observation_space = gym.spaces.Dict({
            "zeta": gym.spaces.Box(-1, 1, (2,)), "alpha": gym.spaces.Discrete(3, start=1),
            "mid": gym.spaces.Box(0, 5, (2, 2)), "text": gym.spaces.Text(10)}, seed=0)
        action_space = gym.spaces.Discrete(2)

        def reset(self, *, seed=None, options=None):
            return {"zeta": np.array([0.5, -0.5]), "alpha": 2, "mid": np.arange(4.0).reshape(2, 2),
                    "text": "hi"}, {}

    gym.register("pbrl-test/DictEnv-v0", entry_point=DictEnv)
    env = envs.make("pbrl-test/DictEnv-v0")
    obs, _ = env.reset()
    np.testing.assert_array_equal(obs, [0, 1, 0, 0, 1, 2, 3, 0.5, -0.5])   # alpha, mid, zeta
    assert env.observation_space.shape == (9,)
    minigrid = envs.make("MiniGrid-LavaGapS5-v0")   # registers MiniGrid's ids
    raw = gym.make("MiniGrid-LavaGapS5-v0")
    flat, _ = minigrid.reset(seed=4)
    d, _ = raw.reset(seed=4)
    np.testing.assert_array_equal(flat, np.concatenate([np.eye(4)[d["direction"]], d["image"].reshape(-1)]))


def test_specs_from_flags_and_files_and_their_errors():
    args = build_parser().parse_args(["--env", "Hopper-v5", "--env-kwargs", '{"forward_reward_weight": 2}',
                                      "--env-wrapper", '{"TimeLimit": {"max_episode_steps": 100}}'])
    key = env_from_flags(args, {})
    assert json.loads(key) == {"id": "Hopper-v5", "kwargs": {"forward_reward_weight": 2},
                               "wrappers": [{"TimeLimit": {"max_episode_steps": 100}}]}
    env = envs.make(key)
    assert env.unwrapped._forward_reward_weight == 2 and env.spec.max_episode_steps == 100
    # the same spec as a YAML mapping gives the same key
    assert envs.key({"wrappers": [{"TimeLimit": {"max_episode_steps": 100}}], "id": "Hopper-v5",
                     "kwargs": {"forward_reward_weight": 2}}) == key
    assert envs.key("dmc:walker-walk") == "dmc:walker-walk"
    for bad, says in (("os:system", "module part"), ({"id": "Hopper-v5", "wrappers": ["Evil"]}, "wrapper"),
                      ({"id": "Hopper-v5", "extra": 1}, "unknown keys"),
                      ({"id": "dmc:walker-walk", "kwargs": {"x": 1}}, "action_repeat"),
                      ({"id": "Hopper-v5", "kwargs": {"f": float("nan")}}, "finite"), ("{not json", "JSON")):
        with pytest.raises(envs.EnvSpecError, match=says):
            envs.key(bad)
    with pytest.raises(envs.EnvSpecError, match="not a DeepMind Control"):
        envs.make("dmc:walker-fly")
    for unbuildable in ("dmc:walker-fly", "metaworld:fly-v3", "NoSuchEnv-v0"):
        with pytest.raises(ConfigError, match="not an env pbrl can build"):
            LocalConfig(env=unbuildable)   # refused before a run folder or process exists
    with pytest.raises(ConfigError, match="SAC needs continuous actions.*prefppo"):
        resolve({}, {}, {"env": "MiniGrid-LavaGapS5-v0", "method": "pebble", "run": "r", "runs_dir": "/tmp/x"})
    for wire in ("os:system", '{"id":"Hopper-v5"}', "dmc:walker-fly", '{"wrappers":["TimeLimit"],"id":"Hopper-v5"}'):
        with pytest.raises(V.Refused):   # only canonical keys of buildable envs pass
            V.check_env_id(wire, "queries/next")


def pbrl_local(tmp_path, run: str, *args: str) -> Path:
    done = subprocess.run([sys.executable, "-m", "pbrl.cli", "local", "--runs-dir", str(tmp_path),
                           "--run", run, *args], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return tmp_path / run


def logged(run_dir: Path, pattern: str) -> list:
    with LogReader(run_dir) as log:
        return [m.msg for m in log.messages([pattern])]


def episodes_of(chunks) -> dict[int, dict[str, np.ndarray]]:
    """Each logged episode's steps, joined across chunks: obs, action, reset_seed."""
    out: dict[int, dict[str, list]] = {}
    for chunk in chunks:
        arrays = {f: S.unpack(getattr(chunk, f), f) for f in ("obs", "action", "reset_seed", "episode_id")}
        for t, episode in enumerate(arrays["episode_id"]):
            steps = out.setdefault(int(episode), {"obs": [], "action": [], "reset_seed": []})
            for f in steps:
                steps[f].append(arrays[f][t])
    return {e: {f: np.asarray(v) for f, v in steps.items()} for e, steps in out.items()}


@pytest.mark.timeout(400)
def test_minigrid_with_ppo_finishes_and_its_log_re_simulates(tmp_path):
    run = pbrl_local(tmp_path, "minigrid", "--env", "MiniGrid-LavaGapS5-v0", "--method", "prefppo",
                     "--steps", "2048", "--budget", "10", "--set", "learner.ppo.rollout_steps=1024",
                     "--set", "learner.eval_episodes=2")
    learner = [m.values for m in logged(run, "metrics/evaluator") if "eval_return" in m.values]
    assert learner and learner[-1]["eval_env_steps"] >= 2048
    import minigrid  # noqa: F401  (registers MiniGrid's ids)

    env = gym.make("MiniGrid-LavaGapS5-v0")   # MiniGrid's own env, flattened here by hand
    episodes = episodes_of(logged(run, "traj/*"))
    assert len(episodes) > 5
    for steps in list(episodes.values())[:5]:
        assert len(set(steps["reset_seed"].tolist())) == 1
        d, _ = env.reset(seed=int(steps["reset_seed"][0]))
        for obs, action in zip(steps["obs"], steps["action"]):
            np.testing.assert_array_equal(obs, np.concatenate([np.eye(4)[d["direction"]], d["image"].reshape(-1)]))
            d, *_ = env.step(int(action))
    assert len(logged(run, "labels/*")) == 10


@pytest.mark.timeout(400)
def test_metaworld_run_records_success_and_reports_the_eval_success_rate(tmp_path):
    run = pbrl_local(tmp_path, "metaworld", "--env", "metaworld:button-press-v3", "--method", "sac",
                     "--steps", "1000", "--set", "learner.eval_episodes=1",
                     "--set", "learner.sac.learning_starts=500", "--set", "learner.eval_every_steps=1000")
    evals = [m.values for m in logged(run, "metrics/evaluator") if "eval_return" in m.values]
    assert evals and all(0.0 <= v["eval_success"] <= 1.0 for v in evals)
    chunks = logged(run, "traj/*")
    success = np.concatenate([S.unpack(c.success, "success") for c in chunks])
    assert success.dtype == bool and len(success) == sum(len(S.unpack(c.obs, "obs")) for c in chunks)
