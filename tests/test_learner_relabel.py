"""The learner consumes reward-model versions: new transitions get r̂, a new version relabels."""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from learner.config import SACConfig
from learner.rewards import RewardModelSource, relabel_buffer, relabel_stale
from learner.sac import SAC
from pbrl.bus import schema as S
from pbrl.bus.session import Bus
from pbrl.config import BusConfig
from pbrl.nets.policy import PolicySpec
from pbrl.nets.reward import RewardEnsemble

from conftest import free_port


def snapshot(version: int, seed: int) -> S.RewardModelSnapshot:
    model = RewardEnsemble(3, 1, members=3, hidden=[16, 16], generator=torch.Generator().manual_seed(seed))
    model.version = version
    model.norm_mean, model.norm_std = 0.5, 2.0
    return model.to_snapshot()


def transitions(n: int, rng: np.random.Generator) -> TensorDict:
    return TensorDict({
        "observation": torch.from_numpy(rng.standard_normal((n, 3), dtype=np.float32)),
        "action": torch.from_numpy(rng.uniform(-2, 2, (n, 1)).astype(np.float32)),
        "env_reward": torch.zeros(n), "reward_version": torch.zeros(n, dtype=torch.int64),
        "reward_std": torch.zeros(n),
        "policy_version": torch.zeros(n, dtype=torch.int64),
        "next": TensorDict({"observation": torch.zeros(n, 3), "reward": torch.zeros(n, 1),
                            "done": torch.zeros(n, 1, dtype=torch.bool),
                            "terminated": torch.zeros(n, 1, dtype=torch.bool)}, [n]),
    }, [n])


def wait_version(source: RewardModelSource, version: int) -> None:
    deadline = time.monotonic() + 10
    while source.version < version:
        assert time.monotonic() < deadline, f"snapshot v{version} never arrived"
        source.poll()
        time.sleep(0.02)


def test_new_version_relabels_the_whole_buffer_and_stale_samples(run_id):
    cfg = BusConfig(mode="peer", connect=[], listen=[f"tcp/127.0.0.1:{free_port()}"])
    with Bus(cfg, run_id, role="tester", process_id="learner") as bus:
        source = RewardModelSource(bus)
        assert source.model is None
        models = bus.publisher(bus.topics.reward_model)
        sac = SAC(PolicySpec("sac", 3, 1, False, [16, 16], [-2.0], [2.0]), SACConfig(buffer_size=5000, batch_size=64), 0)
        rng = np.random.default_rng(0)
        first = source.label(transitions(300, rng))
        assert first["reward_version"].eq(0).all() and first["next", "reward"].eq(0).all()
        sac.add(first)

        models.put(snapshot(1, seed=1))
        wait_version(source, 1)
        sac.add(source.label(transitions(700, rng)))  # new transitions get the newest r̂
        assert relabel_buffer(sac.buffer, source) == 1000
        stored = sac.buffer.storage.get(slice(0, 1000))
        expected = RewardEnsemble.from_snapshot(snapshot(1, seed=1)).predict(stored["observation"], stored["action"])[1]
        torch.testing.assert_close(stored["next", "reward"].squeeze(-1), expected)
        assert stored["reward_version"].eq(1).all()

        models.put(snapshot(2, seed=2))
        wait_version(source, 2)
        batch = relabel_stale(sac.buffer.sample(), source)  # lazy relabeling at sample time
        v2 = RewardEnsemble.from_snapshot(snapshot(2, seed=2))
        assert batch["reward_version"].eq(2).all()
        torch.testing.assert_close(batch["next", "reward"].squeeze(-1),
                                   v2.predict(batch["observation"], batch["action"])[1])
        # a stale or broken snapshot is ignored
        models.put(snapshot(1, seed=5))
        bad = snapshot(3, seed=3)
        bad.norm_std = 0.0
        models.put(bad)
        time.sleep(0.3)
        assert source.poll() is False and source.version == 2


@pytest.mark.timeout(240)
def test_learner_process_relabels_its_buffer_when_a_version_arrives(procs, router, run_id):
    with Bus(BusConfig(connect=[router]), run_id, role="tester", process_id="reward-service") as bus:
        metrics = bus.subscribe(bus.topics.metrics("learner"), S.Metrics)
        models = bus.publisher(bus.topics.reward_model)
        procs.pbrl("learner", "--run", run_id, "--connect", router, "--algo", "sac", "--env", "Pendulum-v1",
                   "--set", "reward=model", "--set", "sac.learning_starts=100000",
                   "--set", "metrics_interval_s=0.3", "--set", "eval_every_steps=0", name="learner")
        procs.pbrl("actor", "--run", run_id, "--connect", router, "--env", "Pendulum-v1",
                   "--seed-steps", "100000", name="actor-0")

        def latest(pred, what, timeout=90):
            deadline = time.monotonic() + timeout
            while time.monotonic() < deadline:
                got = metrics.get(timeout=0.5)
                if got is not None and pred(got.msg.values):
                    return dict(got.msg.values)
            raise AssertionError(what)

        latest(lambda v: v.get("env_steps", 0) >= 512, "the learner stored no transitions")
        models.put(snapshot(1, seed=1))
        first = latest(lambda v: v.get("reward_model_version") == 1, "version 1 never reached the learner")
        assert first["relabeled_transitions"] >= 512
        models.put(snapshot(2, seed=2))
        second = latest(lambda v: v.get("reward_model_version") == 2, "version 2 never reached the learner")
        assert second["relabeled_transitions"] >= first["relabeled_transitions"] + first["env_steps"]


def test_reward_models_are_adopted_by_incarnation_and_env(run_id):
    """From one reward-service incarnation only newer versions; a new incarnation's versions as
    they come (an absurd version cannot shut out the real service); never another env's model."""
    from pbrl.bus.validate import EnvSpec

    port = free_port()
    listen = BusConfig(mode="peer", connect=[], listen=[f"tcp/127.0.0.1:{port}"])
    join = BusConfig(mode="peer", connect=[f"tcp/127.0.0.1:{port}"])
    pendulum = EnvSpec("Pendulum-v1", (3,), (1,), False, 0, (-2.0,), (2.0,))
    with Bus(listen, run_id, role="tester", process_id="learner") as bus:
        source = RewardModelSource(bus, pendulum)

        def served(version: int) -> bool:
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline:
                if source.poll():
                    return source.model.version == version
                time.sleep(0.02)
            return False

        with Bus(join, run_id, role="tester", process_id="stranger") as stranger:
            time.sleep(0.5)
            stranger.publisher(stranger.topics.reward_model).put(snapshot((1 << 64) - 1, seed=9))
            assert served((1 << 64) - 1)
            other_env = RewardEnsemble(17, 6, members=3, hidden=[16, 16]).to_snapshot()
            other_env.version = 5
            stranger.publisher(stranger.topics.reward_model).put(other_env)
            time.sleep(0.5)
            assert not source.poll() and bus.refusals.counts.get("refused/reward/model/env") == 1
        with Bus(join, run_id, role="tester", process_id="reward-service") as service:
            time.sleep(0.5)
            models = service.publisher(service.topics.reward_model)
            models.put(snapshot(3, seed=3))
            assert served(3), "a new incarnation's model is taken whatever its version"
            models.put(snapshot(2, seed=2))
            time.sleep(0.5)
            assert not source.poll() and source.model.version == 3, "an older version of the same incarnation is not"
            models.put(snapshot(4, seed=4))
            assert served(4)
