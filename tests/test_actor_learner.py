"""Actors and the learner as real OS processes over a real zenoh router."""

from __future__ import annotations

import re
import time

import gymnasium as gym
import numpy as np
import pytest

from pbrl.bus import schema as S
from pbrl.bus.session import Bus
from pbrl.config import BusConfig

EVAL = re.compile(r"eval return (-?[\d.]+)")


def learner(procs, router, run_id, *args, name="learner"):
    return procs.pbrl("learner", "--run", run_id, "--connect", router, *args, name=name)


def actor(procs, router, run_id, *args, name="actor-0"):
    return procs.pbrl("actor", "--run", run_id, "--id", name, "--connect", router, *args, name=name)


def evaluator(procs, router, run_id, *args, name="evaluator"):
    return procs.pbrl("evaluator", "--run", run_id, "--connect", router, *args, name=name)


def eval_returns(text: str) -> list[float]:
    return [float(x) for x in EVAL.findall(text)]


@pytest.mark.timeout(600)
def test_sac_learns_pendulum_on_the_true_reward(procs, router, run_id):
    with Bus(BusConfig(connect=[router]), run_id, "test", "test") as bus:
        # read after the run: room for all of it (the evaluator reports its counts every 2 s as
        # well, and a ring of 64 lost the first evaluations of a run slowed to 5 minutes by load)
        evaluations = bus.subscribe(bus.topics.key("metrics/evaluator"), S.Metrics, capacity=4096)
        ep = evaluator(procs, router, run_id, "--env", "Pendulum-v1", "--set", "eval_every_steps=3000")
        time.sleep(2)  # subscribed before the learner's first policy (it would take the cached one)
        lp = learner(procs, router, run_id, "--algo", "sac", "--env", "Pendulum-v1",
                     "--total-env-steps", "9000", "--set", "sac.learning_starts=1000",
                     "--set", "sac.hidden=[128,128]", "--set", "sac.batch_size=128",
                     "--set", "eval_every_steps=3000", "--set", "publish_every_updates=200")
        actor(procs, router, run_id, "--env", "Pendulum-v1", "--seed-steps", "1000")
        assert procs.wait(lp, 560) == 0, procs.output(lp)[-3000:]
        assert procs.wait(ep, 60) == 0, procs.output(ep)[-3000:]  # it exits after the final policy
        published = []
        while (got := evaluations.get(timeout=1.0)) is not None:
            if "eval_return" in got.msg.values:  # (between evaluations it reports its counts)
                published.append(dict(got.msg.values))
    returns = eval_returns(procs.output(ep))
    assert "eval return" not in procs.output(lp)  # the learner's loop evaluates nothing
    assert [v["eval_return"] for v in published] == pytest.approx(returns, abs=0.051)
    steps = [int(v["eval_env_steps"]) for v in published]
    assert steps[0] == 0 and steps[-1] >= 9000 and len(steps) >= 4, steps  # first, every 3,000, final
    assert all(v["eval_random_return"] < -900 for v in published)
    assert returns[0] < -900, f"the untrained policy should be poor: {returns}"
    assert returns[-1] > -400, f"SAC did not learn Pendulum: eval returns {returns}"


@pytest.mark.timeout(400)
def test_ppo_improves_on_cartpole(procs, router, run_id):
    lp = learner(procs, router, run_id, "--algo", "ppo", "--env", "CartPole-v1",
                 "--total-env-steps", "30000", "--set", "ppo.rollout_steps=1024",
                 "--set", "ppo.minibatch_size=256", "--set", "ppo.epochs=4",
                 "--set", "ppo.lr=0.0025", "--set", "ppo.entropy_coeff=0.01",
                 "--set", "eval_every_steps=10000", "--set", "window_chunks=8",
                 "--set", "evaluate_in_loop=true")  # the single-process debugging option
    actor(procs, router, run_id, "--env", "CartPole-v1", "--num-envs", "4")
    assert procs.wait(lp, 360) == 0, procs.output(lp)[-3000:]
    returns = eval_returns(procs.output(lp))
    assert returns[-1] >= max(100.0, 3 * returns[0]), f"PPO did not improve: {returns}"


def wait_metric(sub, key, predicate, timeout, what):
    deadline = time.monotonic() + timeout
    last = None
    while time.monotonic() < deadline:
        got = sub.get(timeout=0.5)
        if got is not None and key in got.msg.values:
            last = got.msg.values[key]
            if predicate(last):
                return last
    raise AssertionError(f"{what}: last {key} = {last}")


@pytest.mark.timeout(240)
def test_late_joining_actor_gets_the_current_policy(procs, router, run_id):
    with Bus(BusConfig(connect=[router]), run_id, role="tester", process_id="tester") as bus:
        metrics = bus.subscribe(bus.topics.metrics("learner"), S.Metrics)
        chunks = bus.subscribe(bus.topics.traj("actor-1"), S.TrajectoryChunk)
        learner(procs, router, run_id, "--algo", "sac", "--env", "Pendulum-v1",
                "--set", "sac.learning_starts=256", "--set", "sac.hidden=[32,32]",
                "--set", "sac.batch_size=32", "--set", "publish_every_updates=64",
                "--set", "metrics_interval_s=0.5")
        first = actor(procs, router, run_id, "--env", "Pendulum-v1", "--seed-steps", "256")
        wait_metric(metrics, "policy_version", lambda v: v >= 3, 150, "learner never published version 3")
        procs.stop(first)  # no new data: once its queue is trained on, the learner holds its UTD
        version, stable_since = None, time.monotonic()  # ratio and publishes no more versions
        while time.monotonic() - stable_since < 4.0:
            v = wait_metric(metrics, "policy_version", lambda v: True, 30, "no learner metrics")
            if v != version:
                version, stable_since = v, time.monotonic()
        actor(procs, router, run_id, "--env", "Pendulum-v1", "--seed-steps", "0", name="actor-1")
        got = chunks.get(timeout=90)
        assert got is not None, "the late actor published nothing"
        acted = S.unpack(got.msg.policy_version)
        assert acted[0] == version >= 3, f"late actor acted with {acted[0]}, learner at {version}"


@pytest.mark.timeout(120)
@pytest.mark.parametrize("env_id", ["HalfCheetah-v5", "Hopper-v5"])
def test_physics_state_in_a_chunk_reproduces_the_observation(procs, router, run_id, env_id):
    with Bus(BusConfig(connect=[router]), run_id, role="tester", process_id="tester") as bus:
        chunks = bus.subscribe(bus.topics.traj("actor-0"), S.TrajectoryChunk)
        actor(procs, router, run_id, "--env", env_id, "--seed-steps", "100000", "--chunk-steps", "64")
        got = [chunks.get(timeout=60) for _ in range(3)]
    assert all(g is not None for g in got), "no chunks arrived"
    env = gym.make(env_id)
    env.reset(seed=123)
    checked = 0
    for g in got:
        c = g.msg
        obs, qpos, qvel, t = (S.unpack(c.obs), S.unpack(c.qpos), S.unpack(c.qvel), S.unpack(c.sim_time))
        assert qpos.shape == (64, env.unwrapped.model.nq) and qvel.shape == (64, env.unwrapped.model.nv)
        for i in range(0, 64, 7):
            env.unwrapped.set_state(qpos[i], qvel[i])
            env.unwrapped.data.time = t[i]
            np.testing.assert_allclose(env.unwrapped._get_obs(), obs[i], rtol=0, atol=1e-5)
            checked += 1
    assert checked >= 27


@pytest.mark.timeout(240)
def test_backpressure_bounds_the_learners_queue_and_holds_the_utd_ratio(procs, router, run_id):
    """A slow learner (UTD 4) and a fast actor: the actor waits for credit, the learner never
    holds more than its window of chunks, and updates track utd x (steps - learning_starts)."""
    with Bus(BusConfig(connect=[router]), run_id, role="tester", process_id="tester") as bus:
        metrics = bus.subscribe(bus.topics.key("metrics/*"), S.Metrics, capacity=1024)
        learner(procs, router, run_id, "--algo", "sac", "--env", "Pendulum-v1",
                "--set", "sac.learning_starts=256", "--set", "sac.utd_ratio=4",
                "--set", "sac.hidden=[64,64]", "--set", "sac.batch_size=64",
                "--set", "window_chunks=4", "--set", "metrics_interval_s=0.5",
                "--set", "eval_every_steps=0")
        actor(procs, router, run_id, "--env", "Pendulum-v1", "--seed-steps", "256",
              "--set", "metrics_interval_s=0.5")
        seen = {"learner": [], "actor-0": []}
        deadline = time.monotonic() + 120   # a loaded machine starts the learner slowly

        def past_warmup() -> int:
            return sum(m.get("env_steps", 0) > 512 for m in seen["learner"])

        while time.monotonic() < deadline and (len(seen["learner"]) < 40 or past_warmup() < 10):
            got = metrics.get(timeout=1.0)
            if got is not None:
                seen.setdefault(got.key.rsplit("/", 1)[1], []).append(dict(got.msg.values))
    learner_m = [m for m in seen["learner"] if m.get("env_steps", 0) > 512]
    actor_m = [m for m in seen["actor-0"] if "chunks" in m]
    assert len(learner_m) >= 10 and actor_m, seen
    assert max(m["pending_chunks"] for m in learner_m) <= 4 + 1
    assert all(m["chunks"] <= m["granted_chunks"] for m in actor_m)
    for m in learner_m:
        due = 4 * (m["env_steps"] - 256)
        assert due - 4 * 64 <= m["updates"] <= due, m  # within one chunk of the ratio
    # after its first window the actor is throttled to the learner's pace, far below its own speed
    rates = [m["env_steps_per_s"] for m in actor_m if "env_steps_per_s" in m][2:]
    assert rates and float(np.mean(rates)) < 400, rates
