"""SAC (twin Q, learned temperature, target critics) with torchrl's SACLoss on a replay buffer.

The update-to-data ratio is SAC's own rule: once ``learning_starts`` env steps are in the buffer,
SAC owes ``utd_ratio`` gradient updates per env step and takes no more data while it owes any, so
the ratio holds however fast the actors run.
"""

from __future__ import annotations

import gymnasium as gym
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers import RandomSampler
from torchrl.modules import MLP, ValueOperator
from torchrl.objectives import SACLoss, SoftUpdate

from learner.config import LearnerConfig, SACConfig
from pbrl.policy_nets import PolicySpec, build_policy, spec_for_env


def build_qvalue(spec: PolicySpec, hidden: list[int]) -> ValueOperator:
    net = MLP(in_features=spec.obs_dim + spec.act_dim, out_features=1, num_cells=hidden,
              activation_class=nn.ReLU)
    return ValueOperator(net, in_keys=["observation", "action"])


class SAC:
    """An off-policy :class:`learner.learner.Algorithm`."""

    def __init__(self, spec: PolicySpec, cfg: SACConfig, seed: int,
                 updates_per_version: int = LearnerConfig.publish_every_updates):
        torch.manual_seed(seed)
        self.cfg = cfg
        self.spec = spec
        self.policy = build_policy(spec)
        self.loss = SACLoss(
            self.policy, build_qvalue(spec, cfg.hidden), num_qvalue_nets=2, loss_function="l2",
            alpha_init=cfg.alpha_init,
            target_entropy=cfg.target_entropy if cfg.target_entropy is not None else -float(spec.act_dim),
            delay_actor=False, delay_qvalue=True,
            deactivate_vmap=True,  # looping over the two critics is ~20% faster than vmap on CPU
        )
        self.loss.make_value_estimator(gamma=cfg.gamma)
        self.target_update = SoftUpdate(self.loss, tau=cfg.tau)
        self.actor_opt = torch.optim.Adam(self.loss.actor_network_params.flatten_keys().values(), lr=cfg.lr)
        self.critic_opt = torch.optim.Adam(self.loss.qvalue_network_params.flatten_keys().values(), lr=cfg.lr)
        self.alpha_opt = torch.optim.Adam([self.loss.log_alpha], lr=cfg.alpha_lr)
        generator = torch.Generator().manual_seed(seed)
        self.buffer = ReplayBuffer(storage=LazyTensorStorage(cfg.buffer_size),
                                   sampler=RandomSampler(), batch_size=cfg.batch_size,
                                   generator=generator)
        self.updates = 0
        self.updates_per_version = updates_per_version
        self.env_steps = 0  # every step added, also those the buffer's capacity has dropped since

    @classmethod
    def build(cls, env: gym.Env, cfg: LearnerConfig) -> "SAC":
        return cls(spec_for_env(env, "sac", cfg.sac.hidden), cfg.sac, cfg.seed, cfg.publish_every_updates)

    def _owed_updates(self) -> float:
        return self.cfg.utd_ratio * max(0, self.env_steps - self.cfg.learning_starts)

    def update_due(self) -> bool:
        """Fewer updates done than the UTD ratio asks for the steps taken."""
        return self.env_steps >= self.cfg.learning_starts and self.updates < self._owed_updates()

    def can_take(self) -> bool:
        return not self.update_due()

    def accepts(self, transitions: TensorDict, policy_version: int) -> bool:
        return True  # off-policy: whichever policy acted

    def add(self, transitions: TensorDict) -> None:
        self.buffer.extend(transitions.exclude("action_log_prob"))
        self.env_steps += transitions.shape[0]

    def resumed(self, warmup_updates: int) -> None:
        """The buffer holds a resumed run's transitions but the critics start fresh: count the
        updates as done but for ``warmup_updates``, which are owed at once."""
        self.updates = int(max(0, self._owed_updates() - warmup_updates))

    def update(self, relabel=None) -> dict[str, float]:
        """One gradient step; ``relabel(batch)`` may rewrite the sampled rewards first."""
        batch = self.buffer.sample()
        if relabel is not None:
            batch = relabel(batch)
        out = self.loss(batch)
        self.critic_opt.zero_grad(set_to_none=True)
        self.actor_opt.zero_grad(set_to_none=True)
        self.alpha_opt.zero_grad(set_to_none=True)
        (out["loss_qvalue"] + out["loss_actor"] + out["loss_alpha"]).backward()
        self.critic_opt.step()
        self.actor_opt.step()
        self.alpha_opt.step()
        self.target_update.step()
        self.updates += 1
        return {"loss/critic": out["loss_qvalue"].item(), "loss/actor": out["loss_actor"].item(),
                "loss/alpha": out["loss_alpha"].item(), "alpha": out["alpha"].item(),
                "entropy": out["entropy"].item()}
