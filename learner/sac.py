"""SAC (twin Q, learned temperature, target critics) on a torchrl replay buffer, on any device.

The update is one fused step (:func:`sac_losses`): the actor runs once on [s; s'], the twin
critics are stacked parameters evaluated by one batched matmul per layer for all their inputs
(live, held fixed for the actor, target), one backward, one fused Adam step over every parameter,
one foreach Polyak average; the losses stay on the device until the learner reports them.
``sac.compile`` puts the step through torch.compile (with CUDA graphs on a GPU). The losses are
those of torchrl's SACLoss; tests/test_learner_sac.py checks them against a plain implementation.

The update-to-data ratio is SAC's own rule: once ``learning_starts`` env steps are in the buffer,
SAC owes ``utd_ratio`` gradient updates per env step and takes no more data while it owes any, so
the ratio holds however fast the actors run.

The field's variants are switches of :class:`learner.config.SACConfig`:

- PEBBLE's unsupervised pre-training (``unsup_steps``): from ``learning_starts`` on, updates train
  on the state-entropy reward (pbrl/nets/state_entropy.py) instead of the stored one, for
  ``unsup_steps`` env steps and until a reward model has labeled the buffer; then the critics are
  reinitialised (``reset_critic``), as PEBBLE does once the learned reward takes over.
- RUNE (``rune_beta0``): each sampled batch trains on r̂_mean + β_t · r̂_std, the ensemble's std
  stored beside its mean, β_t = β_0 (1 − ρ)^env_steps.
- QPA's hybrid experience replay (``hybrid_fraction``): that share of every batch comes from the
  most recently added transitions (``hybrid_recent``, or ``hybrid_recent_episodes`` full
  episodes' worth), the rest from the whole buffer.
"""

from __future__ import annotations

import logging
import math

import gymnasium as gym
import torch
import torch.nn.functional as F
from tensordict import TensorDict
from torch import nn
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers import RandomSampler
from torchrl.modules import MLP, ValueOperator

from learner.config import LearnerConfig, SACConfig
from pbrl import devices
from pbrl.nets.state_entropy import StateEntropyReward
from pbrl.nets.policy import PolicySpec, build_policy, spec_for_env

log = logging.getLogger(__name__)


def build_qvalue(spec: PolicySpec, hidden: list[int]) -> ValueOperator:
    """One Q-network as a torchrl module (the offline losses' critic)."""
    net = MLP(in_features=spec.obs_dim + spec.act_dim, out_features=1, num_cells=hidden,
              activation_class=nn.ReLU)
    return ValueOperator(net, in_keys=["observation", "action"])


class TwinCritics(nn.Module):
    """``n`` Q-networks (s, a) -> Q as stacked parameters, so that one batched matmul per layer
    evaluates all of them: weight ``i`` is [n, in, out], bias ``i`` [n, 1, out]. Each member is
    initialised as torch's nn.Linear initialises a layer of its size."""

    def __init__(self, in_dim: int, hidden: list[int], n: int = 2):
        super().__init__()
        sizes = [in_dim, *hidden, 1]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for d_in, d_out in zip(sizes[:-1], sizes[1:]):
            layers = [nn.Linear(d_in, d_out) for _ in range(n)]
            self.weights.append(nn.Parameter(torch.stack([l.weight.detach().T for l in layers])))
            self.biases.append(nn.Parameter(torch.stack([l.bias.detach()[None] for l in layers])))

    def params(self) -> list[torch.Tensor]:
        return [*self.weights, *self.biases]

    @staticmethod
    def evaluate(x: torch.Tensor, weights, biases) -> torch.Tensor:
        """Q [m, B] of inputs x [m, B, in] under stacked parameters of m members."""
        for i, (w, b) in enumerate(zip(weights, biases)):
            x = torch.baddbmm(b, x, w)
            if i < len(weights) - 1:
                x = F.relu(x)
        return x.squeeze(-1)


def _tanh_normal_sample(loc, scale, noise, half_range, centre):
    """A reparameterised sample of the policy's TanhNormal (torchrl's: N(loc, scale) squashed by
    tanh into [low, high]) and its log-probability, from standard normal ``noise``."""
    u = loc + scale * noise
    action = centre + half_range * torch.tanh(u)
    log_normal = -0.5 * noise.square() - scale.log() - 0.5 * math.log(2 * math.pi)
    log_det = 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u)) + half_range.log()
    return action, (log_normal - log_det).sum(-1)


def sac_losses(actor_net, critics: TwinCritics, target: list[torch.Tensor], log_alpha: torch.Tensor,
               obs, action, reward, next_obs, terminated, noise, half_range, centre,
               gamma: float, target_entropy: float) -> dict[str, torch.Tensor]:
    """SAC's three losses (Haarnoja et al. 2018, as torchrl's SACLoss defines them) on one batch.

    The critics regress Σ_i mean (Q_i(s, a) − y)², y = r + γ (1 − terminated) (min_i Q̄_i(s', a')
    − α log π(a'|s')), a' ~ π(s'), Q̄ the target critics; the actor minimises mean(α log π(ã|s) −
    min_i Q_i(s, ã)) through ã ~ π(s) with the critics held fixed; the temperature minimises
    mean(−log α (log π(ã|s) + H̄)). One backward of the sum gives each part its gradient and
    nothing else; each evaluation asks autograd for only what it needs (the target: nothing; the
    fixed critics: the gradient of their input), which is most of the saving over separate
    CleanRL-style updates."""
    batch = obs.shape[0]
    n = critics.weights[0].shape[0]
    alpha = log_alpha.exp().detach()
    live = len(critics.weights)
    with torch.no_grad():
        loc, scale = actor_net(next_obs)
        pi_next, log_pi_next = _tanh_normal_sample(loc, scale, noise[batch:], half_range, centre)
        x = torch.cat([next_obs, pi_next], -1).expand(n, -1, -1)
        q_next = TwinCritics.evaluate(x, target[:live], target[live:]).min(0).values
        y = reward + gamma * (1.0 - terminated) * (q_next - alpha * log_pi_next)
    q_data = TwinCritics.evaluate(torch.cat([obs, action], -1).expand(n, -1, -1),
                                  critics.weights, critics.biases)
    loc, scale = actor_net(obs)
    pi, log_pi = _tanh_normal_sample(loc, scale, noise[:batch], half_range, centre)
    q_pi = TwinCritics.evaluate(torch.cat([obs, pi], -1).expand(n, -1, -1),
                                [w.detach() for w in critics.weights],
                                [b.detach() for b in critics.biases]).min(0).values
    critic_loss = (q_data - y).square().mean(-1).sum()
    actor_loss = (alpha * log_pi - q_pi).mean()
    alpha_loss = (-log_alpha * (log_pi.detach() + target_entropy)).mean()
    return {"loss": critic_loss + actor_loss + alpha_loss, "loss/critic": critic_loss.detach(),
            "loss/actor": actor_loss.detach(), "loss/alpha": alpha_loss.detach(), "alpha": alpha,
            "entropy": -log_pi.detach().mean()}


class HybridSampler(RandomSampler):
    """QPA's hybrid replay: ``fraction`` of each batch uniformly from the ``recent`` newest
    transitions, the rest uniformly from the whole storage. ``written()`` is the number of
    transitions ever written (the storage is a ring filled in order)."""

    def __init__(self, fraction: float, recent: int, written, generator: torch.Generator):
        self.fraction = fraction
        self.recent = recent
        self.written = written
        self.generator = generator

    def sample(self, storage, batch_size: int) -> tuple[torch.Tensor, dict]:
        size = len(storage)
        if size == 0:
            raise RuntimeError("Cannot sample from an empty storage.")
        n_recent = round(self.fraction * batch_size)
        window = min(self.recent, size)
        uniform = torch.randint(size, (batch_size - n_recent,), generator=self.generator)
        back = torch.randint(window, (n_recent,), generator=self.generator)
        newest = (self.written() - 1 - back) % storage.max_size
        return torch.cat([uniform, newest]), {}


class SAC:
    """An off-policy :class:`learner.learner.Algorithm`."""

    def __init__(self, spec: PolicySpec, cfg: SACConfig, seed: int,
                 updates_per_version: int = LearnerConfig.publish_every_updates,
                 reward_from_model: bool = False, episode_steps: int = 1000, device: str = "cpu"):
        torch.manual_seed(seed)
        self.cfg = cfg
        self.spec = spec
        self.device = devices.resolve(device, "learner.device")
        self.policy = build_policy(spec).to(self.device)
        self.actor_net = self.policy.module[0].module  # observation -> (loc, scale)
        self.critics = TwinCritics(spec.obs_dim + spec.act_dim, cfg.hidden).to(self.device)
        self.target = [p.detach().clone() for p in self.critics.params()]
        low = torch.tensor(spec.action_low, device=self.device)
        high = torch.tensor(spec.action_high, device=self.device)
        self.half_range, self.centre = (high - low) / 2, (high + low) / 2
        self.log_alpha = torch.tensor(math.log(cfg.alpha_init), device=self.device, requires_grad=True)
        self.target_entropy = cfg.target_entropy if cfg.target_entropy is not None else -float(spec.act_dim)
        fused = {"fused": True} if self.device.type in ("cpu", "cuda") else {}
        self.optimizer = torch.optim.Adam([
            {"params": list(self.policy.parameters()), "lr": cfg.lr},
            {"params": self.critics.params(), "lr": cfg.lr},
            {"params": [self.log_alpha], "lr": cfg.alpha_lr}], **fused)
        # with sac.compile the losses (forward and backward, one graph each) are compiled; the
        # optimizer step and the Polyak average are single fused/foreach kernels already. CUDA
        # graphs on a GPU.
        self._losses = (torch.compile(sac_losses, fullgraph=True,
                                      mode="reduce-overhead" if self.device.type == "cuda" else None)
                        if cfg.compile else sac_losses)
        generator = torch.Generator().manual_seed(seed)
        self.generator = torch.Generator().manual_seed(seed + 1)
        self.noise_generator = torch.Generator(self.device).manual_seed(seed + 2)
        recent = cfg.hybrid_recent or cfg.hybrid_recent_episodes * episode_steps
        sampler = (HybridSampler(cfg.hybrid_fraction, recent, lambda: self.env_steps, self.generator)
                   if cfg.hybrid_fraction else RandomSampler())
        self.buffer = ReplayBuffer(storage=LazyTensorStorage(cfg.buffer_size, device=self.device),
                                   sampler=sampler, batch_size=cfg.batch_size, generator=generator)
        self.updates = 0
        self.updates_per_version = updates_per_version
        self.env_steps = 0  # every step added, also those the buffer's capacity has dropped since
        self.intrinsic = StateEntropyReward(cfg.unsup_k) if cfg.unsup_steps else None
        self.pretraining = bool(cfg.unsup_steps)
        self.pretrain_updates = 0          # updates trained on the intrinsic reward
        self.critic_resets = 0
        self.reward_ready = not reward_from_model  # a reward model has labeled the buffer

    def _train_step(self, obs, action, reward, next_obs, terminated, noise) -> dict[str, torch.Tensor]:
        """One gradient step of the actor, critics and temperature, and the critics' Polyak
        average; returns the losses as tensors (read them only when reporting: each read waits
        for the device)."""
        out = self._losses(self.actor_net, self.critics, self.target, self.log_alpha, obs, action,
                         reward, next_obs, terminated, noise, self.half_range, self.centre,
                         self.cfg.gamma, self.target_entropy)
        self.optimizer.zero_grad(set_to_none=True)
        out.pop("loss").backward()
        self.optimizer.step()
        with torch.no_grad():
            torch._foreach_lerp_(self.target, self.critics.params(), self.cfg.tau)
        return out

    @classmethod
    def build(cls, env: gym.Env, cfg: LearnerConfig) -> "SAC":
        return cls(spec_for_env(env, "sac", cfg.sac.hidden), cfg.sac, cfg.seed, cfg.publish_every_updates,
                   reward_from_model=cfg.reward == "model",
                   episode_steps=(env.spec.max_episode_steps if env.spec else None) or 1000,
                   device=cfg.device)

    def reward_model_taken(self) -> None:
        """The buffer is labeled by a reward model from now on: pre-training may end."""
        self.reward_ready = True

    def rune_beta(self) -> float:
        return self.cfg.rune_beta0 * (1.0 - self.cfg.rune_decay) ** self.env_steps

    def reset_critics(self) -> None:
        """Reinitialise both critics and their targets, and forget the critics' optimiser state."""
        fresh = TwinCritics(self.spec.obs_dim + self.spec.act_dim, self.cfg.hidden).to(self.device)
        with torch.no_grad():
            for live, target, new in zip(self.critics.params(), self.target, fresh.params()):
                live.copy_(new)
                target.copy_(new)
                self.optimizer.state.pop(live, None)
        self.critic_resets += 1

    def _end_pretraining_if_due(self) -> None:
        # the updates owed for the unsup_steps env steps after learning_starts (a resumed run owes
        # them already and skips the phase)
        if self.updates < self.cfg.utd_ratio * self.cfg.unsup_steps or not self.reward_ready:
            return
        self.pretraining = False
        if self.cfg.reset_critic:
            self.reset_critics()
        log.info("unsupervised pre-training ended at %d env steps after %d updates%s", self.env_steps,
                 self.pretrain_updates, "; critics reinitialised" if self.cfg.reset_critic else "")

    def _intrinsic_rewards(self, batch: TensorDict) -> torch.Tensor:
        """r_int of the batch's next states among ``unsup_states`` states drawn from the buffer."""
        n = len(self.buffer)
        stored = self.buffer.storage.get(slice(0, n))["observation"]  # a view of the storage
        pick = torch.randint(n, (min(n, self.cfg.unsup_states),), generator=self.generator)
        refs = stored[pick.to(stored.device)]
        return self.intrinsic(batch["next", "observation"], refs)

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
        self.buffer.extend(transitions.exclude("action_log_prob").to(self.device))
        self.env_steps += transitions.shape[0]

    def resumed(self, warmup_updates: int) -> None:
        """The buffer holds a resumed run's transitions but the critics start fresh: count the
        updates as done but for ``warmup_updates``, which are owed at once."""
        self.updates = int(max(0, self._owed_updates() - warmup_updates))

    def update(self, relabel=None) -> dict[str, torch.Tensor]:
        """One gradient step; ``relabel(batch)`` may rewrite the sampled rewards first. The values
        returned are tensors on the device: ``float()`` them only to report."""
        if self.pretraining:
            self._end_pretraining_if_due()
        batch = self.buffer.sample()
        extra = {}
        if self.pretraining:
            r_int = self._intrinsic_rewards(batch)
            batch["next", "reward"] = r_int.unsqueeze(-1)
            self.pretrain_updates += 1
            extra = {"unsup/intrinsic_reward": r_int.mean(), "unsup/active": 1.0}
        else:
            if relabel is not None:
                batch = relabel(batch)
            if self.cfg.rune_beta0:
                beta = self.rune_beta()
                bonus = beta * batch["reward_std"].unsqueeze(-1)
                batch["next", "reward"] = batch["next", "reward"] + bonus
                extra = {"rune/beta": beta, "rune/bonus": bonus.mean()}
            if self.cfg.unsup_steps:
                extra["unsup/active"] = 0.0
        noise = torch.randn((2 * batch.shape[0], self.spec.act_dim), device=self.device,
                            generator=self.noise_generator)
        out = self._train_step(batch["observation"], batch["action"], batch["next", "reward"].reshape(-1),
                         batch["next", "observation"],
                         batch["next", "terminated"].reshape(-1).to(torch.float32), noise)
        self.updates += 1
        return {**out, **extra}
