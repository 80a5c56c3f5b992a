"""PPO with torchrl's ClipPPOLoss and GAE on on-policy batches of chunks.

A batch is a stack of chunks [C, T]: each chunk is a contiguous piece of one environment whose
last step carries its next observation, so GAE runs per chunk along the time dimension and
bootstraps from the critic at chunk ends and truncations."""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.modules import MLP, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from learner.config import PPOConfig
from pbrl.policy_nets import PolicySpec, build_policy


def build_critic(spec: PolicySpec, hidden: list[int]) -> ValueOperator:
    net = MLP(in_features=spec.obs_dim, out_features=1, num_cells=hidden, activation_class=nn.Tanh)
    return ValueOperator(net, in_keys=["observation"])


class PPO:
    def __init__(self, spec: PolicySpec, cfg: PPOConfig, seed: int, total_env_steps: int):
        torch.manual_seed(seed)
        self.cfg = cfg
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
        self.iterations = 0

    def update(self, chunks: list[TensorDict]) -> dict[str, float]:
        """One PPO iteration on a list of chunk transition dicts of equal length T."""
        batch = torch.stack(chunks)  # [C, T]
        with torch.no_grad():
            self.gae(batch)
        flat = batch.reshape(-1)
        if self.cfg.anneal_lr and self.total_updates:
            frac = max(0.0, 1.0 - self.iterations / self.total_updates)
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
        self.iterations += 1
        return {k: v / max(steps, 1) for k, v in stats.items()}
