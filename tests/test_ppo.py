"""PrefPPO's additions to learner/ppo.py: observation statistics that travel with the weights,
reward scaling by the running std of the discounted return, re-evaluation of a pending rollout
with the newest reward model, and the critic refit when that model changed.

Rollouts are real: a gymnasium env stepped with the PPO policy, packed into TrajectoryChunks as
an actor packs them and read back with the learner's chunk_to_transitions. The references
(numpy statistics, a plain-loop discounted return, the reward ensemble's own predictions) are
computed here, from the raw data recorded while stepping."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from learner.config import LearnerConfig, PPOConfig
from learner.ppo import PPO, discounted_returns
from learner.rewards import RewardModelSource, relabel_stale
from learner.transitions import chunk_to_transitions
from pbrl.bus import schema as S
from pbrl.bus import validate as V
from pbrl.nets.policy import RunningMeanStd, act, build_policy, from_message, obs_normaliser, to_message
from pbrl.nets.reward import RewardEnsemble

CHUNK = 64


def small_ppo(env_id: str, **overrides) -> PPO:
    ppo_cfg = PPOConfig(**{"hidden": [16, 16], "rollout_steps": 4 * CHUNK, "minibatch_size": 64,
                           "epochs": 2, **overrides})
    cfg = LearnerConfig(algo="ppo", env=env_id, seed=0, ppo=ppo_cfg)
    env = gym.make(env_id)
    try:
        return PPO.build(env, cfg)
    finally:
        env.close()


class Stepper:
    """One env stepped with a policy, cut into chunks as actors/actor.py cuts them."""

    def __init__(self, env_id: str, seed: int, obs_scale: float = 1.0):
        self.env = gym.make(env_id)
        self.obs, _ = self.env.reset(seed=seed)
        self.obs_scale = obs_scale  # scaled observations: statistics far from (0, 1)
        self.raw: list[dict[str, np.ndarray]] = []  # what each chunk held, for the references

    def chunk(self, policy, version: int = 0):
        rows = {k: [] for k in ("obs", "action", "reward", "terminated", "truncated", "log_prob")}
        next_obs, next_at = [], []
        for t in range(CHUNK):
            obs = np.asarray(self.obs, np.float32) * self.obs_scale
            with set_exploration_type(ExplorationType.RANDOM):
                a, lp = act(policy, obs.reshape(1, -1))
            space = self.env.action_space
            nxt, r, term, trunc, _ = self.env.step(np.clip(a[0], space.low, space.high))
            for k, v in (("obs", obs), ("action", a[0]), ("reward", r), ("terminated", term),
                         ("truncated", trunc), ("log_prob", lp[0])):
                rows[k].append(v)
            if term or trunc or t == CHUNK - 1:
                next_obs.append(np.asarray(nxt, np.float32) * self.obs_scale)
                next_at.append(t)
            self.obs = self.env.reset()[0] if term or trunc else nxt
        msg = S.TrajectoryChunk(env_id=self.env.spec.id)
        S.pack(np.asarray(rows["obs"], np.float32), msg.obs)
        S.pack(np.asarray(rows["action"], np.float32), msg.action)
        S.pack(np.asarray(rows["reward"], np.float32), msg.env_reward)
        S.pack(np.asarray(rows["terminated"], bool), msg.terminated)
        S.pack(np.asarray(rows["truncated"], bool), msg.truncated)
        S.pack(np.full(CHUNK, version, np.int64), msg.policy_version)
        S.pack(np.asarray(next_at, np.int64), msg.next_obs_step)
        S.pack(np.asarray(next_obs, np.float32), msg.next_obs)
        S.pack(np.asarray(rows["log_prob"], np.float32), msg.log_prob)
        self.raw.append({k: np.asarray(v) for k, v in rows.items()})
        return chunk_to_transitions(S.decode(S.encode(msg), S.TrajectoryChunk, "traj/test"), "traj/test")

    def fill(self, ppo: PPO, label=lambda td: td) -> None:
        while not ppo.update_due():
            ppo.add(label(self.chunk(ppo.policy)))


def deterministic_actions(policy, obs: np.ndarray) -> np.ndarray:
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        return act(policy, obs)[0]


def test_running_mean_std_is_numpys_mean_and_var_of_everything_fed():
    rng = np.random.default_rng(0)
    norm = RunningMeanStd(4)
    fed = []
    for n in (1, 7, 300, 2, 1000):  # uneven batches, far from zero mean and unit variance
        x = rng.normal(50.0, [0.1, 1.0, 10.0, 300.0], size=(n, 4))
        norm.update(torch.from_numpy(x).float())
        fed.append(x.astype(np.float32))
    every = np.concatenate(fed).astype(np.float64)
    assert float(norm.count) == len(every)
    np.testing.assert_allclose(norm.mean.numpy(), every.mean(0), rtol=1e-10)
    np.testing.assert_allclose(norm.var.numpy(), every.var(0), rtol=1e-8)
    probe = rng.normal(50.0, 300.0, size=(64, 4)).astype(np.float32)
    expected = np.clip((probe - every.mean(0)) / np.sqrt(every.var(0) + 1e-8), -10, 10)
    np.testing.assert_allclose(norm(torch.from_numpy(probe)).numpy(), expected, rtol=1e-5, atol=1e-5)


def test_learner_obs_statistics_are_numpys_of_every_rollout_observation():
    ppo = small_ppo("Hopper-v5")
    assert ppo.spec.obs_norm and ppo.obs_norm is not None
    assert obs_normaliser(ppo.critic) is ppo.obs_norm  # the critic reads through the same statistics
    stepper = Stepper("Hopper-v5", seed=1, obs_scale=5.0)
    for _ in range(2):
        stepper.fill(ppo)
        before = ppo.obs_norm.mean.clone()
        stats = ppo.update()
        assert not torch.equal(before, ppo.obs_norm.mean)
    every = np.concatenate([c["obs"] for c in stepper.raw]).astype(np.float64)
    assert stats["ppo/obs_norm_count"] == len(every) == 2 * ppo.cfg.rollout_steps
    np.testing.assert_allclose(ppo.obs_norm.mean.numpy(), every.mean(0), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(ppo.obs_norm.var.numpy(), every.var(0), rtol=1e-7, atol=1e-12)


def test_obs_statistics_travel_with_the_weights_to_the_actors():
    ppo = small_ppo("Pendulum-v1")
    stepper = Stepper("Pendulum-v1", seed=2, obs_scale=3.0)
    stepper.fill(ppo)
    ppo.update()
    assert float(ppo.obs_norm.count) == ppo.cfg.rollout_steps
    # as an actor takes weights (actors/actor.py _take_weights): check, then rebuild from the message
    msg = S.decode(S.encode(to_message(ppo.policy, ppo.spec, 1)), S.PolicyWeights, "policy/weights")
    V.check_policy_spec(msg, "policy/weights", V.EnvSpec.of("Pendulum-v1"))
    actor_policy, spec = from_message(msg)
    assert spec == ppo.spec and spec.obs_norm
    torch.testing.assert_close(obs_normaliser(actor_policy).mean, ppo.obs_norm.mean)
    obs = np.concatenate([c["obs"] for c in stepper.raw])[::7]
    learner_actions = deterministic_actions(ppo.policy, obs)
    np.testing.assert_allclose(deterministic_actions(actor_policy, obs), learner_actions, rtol=1e-6, atol=1e-6)
    # an actor holding an older version updates it in place, statistics included
    held, _ = from_message(S.decode(S.encode(to_message(build_policy(spec), spec, 0)), S.PolicyWeights, "p"))
    from_message(msg, held)
    np.testing.assert_allclose(deterministic_actions(held, obs), learner_actions, rtol=1e-6, atol=1e-6)
    # the same weights with default (unit) statistics act otherwise: the statistics matter
    unit = build_policy(spec)
    unit.load_state_dict(ppo.policy.state_dict())
    obs_normaliser(unit).load_state_dict(RunningMeanStd(spec.obs_dim).state_dict())
    assert float(obs_normaliser(unit).count) == 0
    assert not np.allclose(deterministic_actions(unit, obs), learner_actions, atol=1e-3)


class LocalSource:
    """A reward source without a bus: the newest model (a real RewardEnsemble) and a version that
    grows with every model taken, labeling with RewardModelSource's own code."""

    label = RewardModelSource.label

    def __init__(self):
        self.model: RewardEnsemble | None = None
        self.version = 0

    def take(self, model: RewardEnsemble) -> None:
        self.model = model
        self.version += 1


def ensemble(seed: int) -> RewardEnsemble:
    model = RewardEnsemble(3, 1, members=3, hidden=[16, 16],
                           generator=torch.Generator().manual_seed(seed))
    model.norm_mean, model.norm_std = 0.3, 1.7
    return model


@pytest.mark.parametrize("reward_norm", [False, True])
def test_a_new_reward_version_relabels_the_pending_rollout_and_refits_the_critic(reward_norm):
    ppo = small_ppo("Pendulum-v1", reward_norm=reward_norm, value_refit_epochs=3)
    source = LocalSource()
    relabel = lambda batch: relabel_stale(batch, source)  # noqa: E731  (what the learner passes)
    stepper = Stepper("Pendulum-v1", seed=3)
    v1, v2 = ensemble(1), ensemble(2)

    source.take(v1)
    stepper.fill(ppo, source.label)
    first = ppo.update(relabel)
    assert first["ppo/value_refit"] == 1.0  # the critic had only seen no reward model yet
    stepper.fill(ppo, source.label)
    same = ppo.update(relabel)
    assert same["ppo/value_refit"] == 0.0 and "loss/critic_refit" not in same

    for _ in range(3):  # a rollout labeled by v1 is pending...
        ppo.add(source.label(stepper.chunk(ppo.policy)))
    source.take(v2)     # ...when v2 arrives; the rollout's last chunk is labeled by v2 already
    ppo.add(source.label(stepper.chunk(ppo.policy)))
    pending = torch.stack(ppo.rollout)
    assert pending["reward_version"][:3].eq(1).all() and pending["reward_version"][3].eq(2).all()
    stats = ppo.update(relabel)

    batch = ppo.last_batch
    assert batch.shape == (4, CHUNK) and batch["reward_version"].eq(2).all()
    obs = torch.from_numpy(np.concatenate([c["obs"] for c in stepper.raw[-4:]]))
    actions = torch.from_numpy(np.concatenate([c["action"] for c in stepper.raw[-4:]]))
    expected = v2.predict(obs, actions)[1].reshape(4, CHUNK)
    assert not torch.allclose(v1.predict(obs, actions)[1].reshape(4, CHUNK), expected, atol=1e-3)
    scale = stats["ppo/reward_scale"]
    if reward_norm:
        assert scale != 1.0
        expected = (expected * scale).clamp(-10, 10)
    else:
        assert scale == 1.0
    torch.testing.assert_close(batch["next", "reward"].squeeze(-1), expected, rtol=1e-5, atol=1e-5)
    assert stats["ppo/value_refit"] == 1.0 and stats["ppo/reward_version"] == 2.0
    assert np.isfinite(stats["loss/critic_refit"])


def test_value_refit_can_be_turned_off():
    ppo = small_ppo("Pendulum-v1", value_refit_epochs=0)
    source = LocalSource()
    source.take(ensemble(1))
    Stepper("Pendulum-v1", seed=4).fill(ppo, source.label)
    stats = ppo.update(lambda batch: relabel_stale(batch, source))
    assert stats["ppo/value_refit"] == 0.0 and "loss/critic_refit" not in stats


def reference_returns(raw: list[dict[str, np.ndarray]], gamma: float) -> np.ndarray:
    """Each chunk's discounted return, step by step, restarting after every episode's end."""
    out = []
    for chunk in raw:
        g = 0.0
        for r, term, trunc in zip(chunk["reward"], chunk["terminated"], chunk["truncated"]):
            g = float(r) + gamma * g
            out.append(g)
            if term or trunc:
                g = 0.0
    return np.asarray(out)


def test_reward_scale_is_the_running_std_of_the_discounted_return():
    ppo = small_ppo("Hopper-v5", obs_norm=False)
    assert ppo.obs_norm is None and not ppo.spec.obs_norm
    stepper = Stepper("Hopper-v5", seed=5)
    for _ in range(3):
        stepper.fill(ppo)
        stats = ppo.update()
    assert stats["ppo/obs_norm_count"] == 0.0
    ends = sum(int(c["terminated"].sum()) for c in stepper.raw)
    assert ends > 3, "the rollouts should hold terminations, to check the accumulator restarts"
    returns = reference_returns(stepper.raw, ppo.cfg.gamma)
    scale = 1.0 / np.sqrt(returns.var() + 1e-8)
    np.testing.assert_allclose(stats["ppo/reward_scale"], scale, rtol=1e-6)
    no_restart = reference_returns([{**c, "terminated": c["terminated"] & False} for c in stepper.raw],
                                   ppo.cfg.gamma)
    assert abs(1.0 / np.sqrt(no_restart.var() + 1e-8) / scale - 1) > 1e-3  # the restarts matter
    last = np.stack([c["reward"] for c in stepper.raw[-4:]]).astype(np.float64)
    np.testing.assert_allclose(ppo.last_batch["next", "reward"].squeeze(-1).numpy(),
                               np.clip(last * scale, -10, 10), rtol=1e-5, atol=1e-6)
    # the accumulator itself, on one rollout [C, T]
    done = ppo.last_batch["next", "done"]
    g = discounted_returns(torch.from_numpy(last).unsqueeze(-1), done, ppo.cfg.gamma)
    np.testing.assert_allclose(g.numpy().reshape(-1), reference_returns(stepper.raw[-4:], ppo.cfg.gamma),
                               rtol=1e-9)


def test_reward_norm_off_trains_on_the_reward_as_given():
    ppo = small_ppo("Pendulum-v1", reward_norm=False, obs_norm=False)
    stepper = Stepper("Pendulum-v1", seed=6)
    stepper.fill(ppo)
    stats = ppo.update()
    assert stats["ppo/reward_scale"] == 1.0 and stats["ppo/value_refit"] == 0.0  # env reward: no model
    rewards = np.stack([c["reward"] for c in stepper.raw]).astype(np.float32)
    np.testing.assert_array_equal(ppo.last_batch["next", "reward"].squeeze(-1).numpy(), rewards)
