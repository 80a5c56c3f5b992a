"""SAC (twin Q, learned temperature, target critics) with torchrl's SACLoss on a replay buffer."""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torch import nn
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers import RandomSampler
from torchrl.modules import MLP, ValueOperator
from torchrl.objectives import SACLoss, SoftUpdate

from learner.config import SACConfig
from pbrl.policy_nets import PolicySpec, build_policy


def build_qvalue(spec: PolicySpec, hidden: list[int]) -> ValueOperator:
    net = MLP(in_features=spec.obs_dim + spec.act_dim, out_features=1, num_cells=hidden,
              activation_class=nn.ReLU)
    return ValueOperator(net, in_keys=["observation", "action"])


class SAC:
    def __init__(self, spec: PolicySpec, cfg: SACConfig, seed: int):
        torch.manual_seed(seed)
        self.cfg = cfg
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

    def add(self, transitions: TensorDict) -> None:
        self.buffer.extend(transitions.exclude("action_log_prob"))

    def __len__(self) -> int:
        return len(self.buffer)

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
