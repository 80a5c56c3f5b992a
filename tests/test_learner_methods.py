"""The field's policy-side methods in SAC: PEBBLE's pre-training, RUNE's bonus, QPA's hybrid replay."""

from __future__ import annotations

import math
import time

import numpy as np
import torch
from tensordict import TensorDict

import pbrl.nets.state_entropy as state_entropy
from learner.config import LearnerConfig, SACConfig
from learner.learner import Learner
from learner.rewards import UntrainedReward
from learner.sac import SAC
from pbrl.bus.session import Bus
from pbrl.config import BusConfig
from pbrl.nets.policy import PolicySpec
from pbrl.nets.reward import RewardEnsemble
from pbrl.bus.validate import EnvSpec

from conftest import free_port
from test_learner_relabel import snapshot

SPEC = PolicySpec("sac", 3, 1, False, [16, 16], [-2.0], [2.0])


def transitions(n: int, rng: np.random.Generator, start: int = 0) -> TensorDict:
    """Pendulum-sized transitions; env_reward holds each one's running index."""
    obs = torch.from_numpy(rng.standard_normal((n, 3), dtype=np.float32))
    return TensorDict({
        "observation": obs,
        "action": torch.from_numpy(rng.uniform(-2, 2, (n, 1)).astype(np.float32)),
        "env_reward": torch.arange(start, start + n, dtype=torch.float32),
        "reward_version": torch.zeros(n, dtype=torch.int64), "reward_std": torch.zeros(n),
        "policy_version": torch.zeros(n, dtype=torch.int64),
        "next": TensorDict({"observation": obs + 0.1, "reward": torch.zeros(n, 1),
                            "done": torch.zeros(n, 1, dtype=torch.bool),
                            "terminated": torch.zeros(n, 1, dtype=torch.bool)}, [n]),
    }, [n])


def test_intrinsic_reward_is_the_kth_neighbour_distance_computed_by_brute_force(monkeypatch):
    rng = np.random.default_rng(0)
    x, refs = rng.standard_normal((37, 4)), rng.standard_normal((211, 4))
    brute = np.sort(np.sqrt(((x[:, None, :] - refs[None, :, :]) ** 2).sum(-1)), axis=1)
    monkeypatch.setattr(state_entropy, "_BLOCK_ELEMENTS", 211 * 5)  # blocks of 5 rows
    for k in (1, 3, 5):
        got = state_entropy.kth_neighbour_distance(torch.from_numpy(x).float(), torch.from_numpy(refs).float(), k)
        np.testing.assert_allclose(got.numpy(), brute[:, k - 1], rtol=1e-4, atol=1e-5)
    ties = np.repeat(refs[:40], 5, axis=0)  # every neighbour five times over
    brute_ties = np.sort(np.sqrt(((x[:, None, :] - ties[None, :, :]) ** 2).sum(-1)), axis=1)
    for k in (1, 5, 6, 12):
        got = state_entropy.kth_neighbour_distance(torch.from_numpy(x).float(), torch.from_numpy(ties).float(), k)
        np.testing.assert_allclose(got.numpy(), brute_ties[:, k - 1], rtol=1e-4, atol=1e-5)
    reward = state_entropy.StateEntropyReward(k=5)
    r = reward(torch.from_numpy(x).float(), torch.from_numpy(refs).float()).numpy()
    raw = np.log(1.0 + brute[:, 4])
    np.testing.assert_allclose(r, raw / raw.std(), rtol=1e-3)  # the first batch sets the running std
    more = rng.standard_normal((50, 4))
    reward(torch.from_numpy(more).float(), torch.from_numpy(refs).float())
    both = np.concatenate([raw, np.log(1.0 + np.sort(np.sqrt(((more[:, None] - refs[None]) ** 2).sum(-1)), 1)[:, 4])])
    assert math.isclose(reward.std, both.std(), rel_tol=1e-3)


def feed(learner: Learner, steps: int, rng, chunk: int = 50) -> None:
    """Add labeled transitions as the shell does and run the updates they make due."""
    for _ in range(steps // chunk):
        learner.algo.add(learner._labeled(transitions(chunk, rng, learner.env_steps)))
        learner.env_steps += chunk
        while learner._train():
            pass


def test_pretraining_takes_its_steps_then_the_reward_model_relabels_and_the_critics_reset(run_id):
    sac = SACConfig(hidden=[16, 16], batch_size=32, learning_starts=100, unsup_steps=200, unsup_k=3,
                    unsup_states=400, buffer_size=10_000)
    cfg = LearnerConfig(env="Pendulum-v1", reward="model", eval_every_steps=0, sac=sac)
    bus_cfg = BusConfig(mode="peer", connect=[], listen=[f"tcp/127.0.0.1:{free_port()}"])
    rng = np.random.default_rng(1)
    with Bus(bus_cfg, run_id, role="tester", process_id="learner") as bus:
        learner = Learner(bus, cfg)
        models = bus.publisher(bus.topics.reward_model)
        algo = learner.algo
        feed(learner, 300, rng)
        assert algo.updates == 200 and algo.pretrain_updates == 200  # every update so far intrinsic
        assert learner.last_losses["unsup/active"] == 1.0 and learner.last_losses["unsup/intrinsic_reward"] > 0
        feed(learner, 100, rng)  # the steps are done, but no reward model yet: still pre-training
        assert algo.pretraining and algo.pretrain_updates == 300 and algo.critic_resets == 0

        models.put(snapshot(1, seed=1))
        deadline = time.monotonic() + 10
        while learner.rewards.version < 1:
            assert time.monotonic() < deadline, "the reward model never arrived"
            learner.take_reward_model()
            time.sleep(0.02)
        stored = algo.buffer.storage.get(slice(0, len(algo.buffer)))
        model = RewardEnsemble.from_snapshot(snapshot(1, seed=1))
        members, mean, std = model.predict(stored["observation"], stored["action"])
        torch.testing.assert_close(stored["next", "reward"].squeeze(-1), mean)
        assert stored["reward_version"].eq(1).all() and learner.relabeled == 400

        critic_before = [p.detach().clone() for p in algo.critics.params()]
        feed(learner, 50, rng)
        assert not algo.pretraining and algo.critic_resets == 1 and algo.pretrain_updates == 300
        assert learner.last_losses["unsup/active"] == 0.0
        # 50 updates at lr 3e-4 move weights by ~1e-2; a reset draws them afresh
        for i, (before, after) in enumerate(zip(critic_before, algo.critics.params())):
            assert not torch.allclose(before, after, atol=0.05), i
        # the critics' optimiser state started over; the actor's carried on
        assert all(algo.optimizer.state[p]["step"] == 50 for p in algo.critics.params())
        assert all(algo.optimizer.state[p]["step"] == 350 for p in algo.policy.parameters())


def test_without_a_reset_the_critics_carry_over():
    algo = SAC(SPEC, SACConfig(hidden=[16, 16], batch_size=32, learning_starts=100, unsup_steps=100,
                               unsup_states=300, reset_critic=False), 0)
    rng = np.random.default_rng(2)
    algo.add(transitions(300, rng))
    while algo.update_due():
        algo.update()
    assert not algo.pretraining and algo.pretrain_updates == 100 and algo.critic_resets == 0


def test_rune_bonus_follows_its_schedule_and_the_served_models_member_std():
    cfg = SACConfig(hidden=[16, 16], batch_size=64, learning_starts=10, rune_beta0=0.05, rune_decay=0.01)
    algo = SAC(SPEC, cfg, 0)
    rng = np.random.default_rng(3)
    source = UntrainedReward(EnvSpec.of("Pendulum-v1"), seed=4)
    for n in (0, 1, 50, 300):
        algo.env_steps = n
        assert math.isclose(algo.rune_beta(), 0.05 * 0.99 ** n, rel_tol=1e-12)
    algo.env_steps = 0
    labeled = source.label(transitions(200, rng))
    _, mean, std = source.model.predict(labeled["observation"], labeled["action"])
    torch.testing.assert_close(labeled["reward_std"], std)
    torch.testing.assert_close(labeled["next", "reward"].squeeze(-1), mean)
    assert float(std.min()) > 0
    constant = transitions(200, rng)
    constant["reward_std"] = torch.full((200,), 2.0)
    algo.add(constant)
    out = algo.update()
    assert math.isclose(out["rune/beta"], 0.05 * 0.99 ** 200, rel_tol=1e-9)
    assert math.isclose(float(out["rune/bonus"]), out["rune/beta"] * 2.0, rel_tol=1e-5)


def test_hybrid_replay_takes_its_share_from_the_newest_transitions():
    # a ring of 3,000 that has taken 5,000: the newest 500 were written at indices 1500..1999
    cfg = SACConfig(hidden=[16, 16], batch_size=256, buffer_size=3000, hybrid_fraction=0.5, hybrid_recent=500)
    algo = SAC(SPEC, cfg, 0)
    rng = np.random.default_rng(5)
    for start in range(0, 5000, 500):
        algo.add(transitions(500, rng, start))
    draws = torch.cat([algo.buffer.sample()["env_reward"] for _ in range(400)])
    share = float((draws >= 4500).float().mean())
    expected = 0.5 + 0.5 * 500 / 3000  # the hybrid half, and the uniform half's hits on the window
    se = math.sqrt(expected * (1 - expected) / draws.numel())
    assert abs(share - expected) < 4 * se, (share, expected)
    assert float(draws.min()) >= 2000  # nothing overwritten is sampled
    uniform = SAC(SPEC, SACConfig(hidden=[16, 16], batch_size=256, buffer_size=3000), 0)
    for start in range(0, 5000, 500):
        uniform.add(transitions(500, rng, start))
    plain = torch.cat([uniform.buffer.sample()["env_reward"] for _ in range(400)])
    assert abs(float((plain >= 4500).float().mean()) - 500 / 3000) < 0.02
