"""PPO with torchrl's ClipPPOLoss and GAE on on-policy batches of chunks.

A rollout is a stack of chunks [C, T]: each chunk is a contiguous piece of one environment whose
last step carries its next observation, so GAE runs per chunk along the time dimension and
bootstraps from the critic at chunk ends and truncations. Chunks go into the rollout as they come;
once it holds ``rollout_steps`` env steps, one iteration trains on all of it. A chunk acted by a
policy more than ``max_policy_lag`` versions old is refused: too far off-policy for the clipped
objective."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.modules import MLP, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from learner.config import LearnerConfig, PPOConfig
from pbrl.policy_nets import PolicySpec, build_policy, spec_for_env


def build_critic(spec: PolicySpec, hidden: list[int]) -> ValueOperator:
    net = MLP(in_features=spec.obs_dim, out_features=1, num_cells=hidden, activation_class=nn.Tanh)
    return ValueOperator(net, in_keys=["observation"])


class PPO:
    """An on-policy :class:`learner.learner.Algorithm`."""

    updates_per_version = 1  # every iteration's policy goes out: the next rollout must be acted by it
    buffer = None            # no stored transitions: a rollout is labeled as it comes, trained on once

    def __init__(self, spec: PolicySpec, cfg: PPOConfig, seed: int, total_env_steps: int):
        torch.manual_seed(seed)
        self.cfg = cfg
        self.spec = spec
        self.rng = np.random.default_rng(seed)
        self.policy = build_policy(spec)
        self.critic = build_critic(spec, cfg.hidden)
        self.loss = ClipPPOLoss(self.policy, self.critic, clip_epsilon=cfg.clip_epsilon,
                                entropy_coeff=cfg.entropy_coeff, critic_coeff=cfg.critic_coeff,
                                loss_critic_type="l2", normalize_advantage=cfg.normalize_advantage)
        self.gae = GAE(gamma=cfg.gamma, lmbda=cfg.gae_lambda, value_network=self.critic,
                       average_gae=False)
        self.optim = torch.optim.Adam(self.loss.parameters(), lr=cfg.lr, eps=1e-5)
        self.total_updates = max(1, total_env_steps // cfg.rollout_steps) if total_env_steps else 0
        self.updates = 0  # iterations
        self.rollout: list[TensorDict] = []

    @classmethod
    def build(cls, env: gym.Env, cfg: LearnerConfig) -> "PPO":
        return cls(spec_for_env(env, "ppo", cfg.ppo.hidden), cfg.ppo, cfg.seed, cfg.total_env_steps)

    def can_take(self) -> bool:
        return True

    def accepts(self, transitions: TensorDict, policy_version: int) -> bool:
        return int(transitions["policy_version"].min()) >= policy_version - self.cfg.max_policy_lag

    def add(self, transitions: TensorDict) -> None:
        self.rollout.append(transitions)

    def update_due(self) -> bool:
        return sum(td.shape[0] for td in self.rollout) >= self.cfg.rollout_steps

    def resumed(self, warmup_updates: int) -> None:
        """Nothing to restore: the resumed policy acts the next rollout."""

    def update(self, relabel=None) -> dict[str, float]:
        """One PPO iteration on the rollout (chunks of equal length T). ``relabel`` is not used: the
        rollout's rewards come from the reward model of a moment ago."""
        batch = torch.stack(self.rollout)  # [C, T]
        self.rollout = []
        with torch.no_grad():
            self.gae(batch)
        flat = batch.reshape(-1)
        if self.cfg.anneal_lr and self.total_updates:
            frac = max(0.0, 1.0 - self.updates / self.total_updates)
            for group in self.optim.param_groups:
                group["lr"] = frac * self.cfg.lr
        n = flat.shape[0]
        stats = {"loss/objective": 0.0, "loss/critic": 0.0, "loss/entropy": 0.0}
        steps = 0
        for _ in range(self.cfg.epochs):
            order = torch.from_numpy(self.rng.permutation(n))
            for start in range(0, n, self.cfg.minibatch_size):
                mb = flat[order[start:start + self.cfg.minibatch_size]]
                out = self.loss(mb)
                loss = out["loss_objective"] + out["loss_critic"] + out.get("loss_entropy", 0.0)
                self.optim.zero_grad(set_to_none=True)
                loss.backward()
                nn.utils.clip_grad_norm_(self.loss.parameters(), self.cfg.max_grad_norm)
                self.optim.step()
                stats["loss/objective"] += out["loss_objective"].item()
                stats["loss/critic"] += out["loss_critic"].item()
                if "loss_entropy" in out.keys():
                    stats["loss/entropy"] += out["loss_entropy"].item()
                steps += 1
        self.updates += 1
        return {k: v / max(steps, 1) for k, v in stats.items()}
