"""PPO with torchrl's ClipPPOLoss and GAE on on-policy batches of chunks.

A rollout is a stack of chunks [C, T]: each chunk is a contiguous piece of one environment whose
last step carries its next observation, so GAE runs per chunk along the time dimension and
bootstraps from the critic at chunk ends and truncations. Chunks go into the rollout as they come;
once it holds ``rollout_steps`` env steps, one iteration trains on all of it. A chunk acted by a
policy more than ``max_policy_lag`` versions old is refused: too far off-policy for the clipped
objective.

PrefPPO as in Christiano et al. 2017, with CleanRL's ppo_continuous_action normalisations:

- Observations (``obs_norm``): a running mean/std normaliser that is the first layer of the policy
  (pbrl/nets/policy.py), so its statistics travel with the weights and the actors act with them;
  the critic shares the very same module. Each update first merges the rollout's observations
  into the statistics, which then stay fixed through the update's epochs.
- Rewards (``reward_norm``): the reward trained on (r̂ or the env's) is divided by the running
  std of its discounted return and clipped to ±10 (gymnasium's NormalizeReward, as CleanRL uses
  it). See :func:`discounted_returns` for why the return is accumulated per chunk.
- A new reward model: before an update, ``relabel`` brings every transition labeled by an older
  model up to the newest r̂; if the rollout's rewards come from a newer model than the previous
  update saw, the critic (fit for the old reward) is first refit alone for ``value_refit_epochs``
  epochs on the new returns, and GAE is computed again with it."""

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
from pbrl.nets.policy import PolicySpec, RunningMeanStd, build_policy, obs_normaliser, spec_for_env

REWARD_CLIP = 10.0  # CleanRL clips the normalised reward to ±10
REWARD_EPS = 1e-8


def build_critic(spec: PolicySpec, hidden: list[int], obs_norm: nn.Module | None = None) -> ValueOperator:
    """The value net; given the policy's observation normaliser, it reads through that same module."""
    net = MLP(in_features=spec.obs_dim, out_features=1, num_cells=hidden, activation_class=nn.Tanh)
    return ValueOperator(nn.Sequential(obs_norm, net) if obs_norm is not None else net,
                         in_keys=["observation"])


def discounted_returns(reward: torch.Tensor, done: torch.Tensor, gamma: float) -> torch.Tensor:
    """The accumulator of gymnasium's NormalizeReward over a rollout [C, T]: along each chunk,
    ``G_t = r_t + gamma * G_{t-1}``, with ``G_{t-1} = 0`` at the chunk's first step and after a
    step that ended an episode (terminated or truncated: the next step is another episode's).

    Why per chunk: NormalizeReward keeps one accumulator per environment stream, but a rollout's
    chunks come from many actors' environments, in any order, without saying which stream they
    continue, so an accumulator cannot be carried from one chunk to the next. Starting it at 0 in
    each chunk (T steps, 64 by default) keeps the return's scale, which is what the scaling is for
    (the std of a per-step reward would ignore how rewards add up over the horizon, 1/(1-gamma)),
    at the cost of underestimating it a little for horizons longer than a chunk."""
    reward = reward.reshape(reward.shape[0], -1).to(torch.float64)
    done = done.reshape(done.shape[0], -1)
    out = torch.empty_like(reward)
    acc = torch.zeros(reward.shape[0], dtype=torch.float64)
    for t in range(reward.shape[1]):
        acc = reward[:, t] + gamma * acc
        out[:, t] = acc
        acc = torch.where(done[:, t], torch.zeros_like(acc), acc)
    return out


class PPO:
    """An on-policy :class:`learner.learner.Algorithm`."""

    updates_per_version = 1  # every iteration's policy goes out: the next rollout must be acted by it
    buffer = None            # no stored transitions: a rollout is labeled as it comes, trained on once
    # PPO trains on the CPU whatever learner.device says: its 64x64 nets and 2,048-step rollouts
    # are too small for a GPU to pay for the copies (learner.device moves SAC)
    device = torch.device("cpu")

    def __init__(self, spec: PolicySpec, cfg: PPOConfig, seed: int, total_env_steps: int):
        torch.manual_seed(seed)
        self.cfg = cfg
        self.spec = spec
        self.rng = np.random.default_rng(seed)
        self.policy = build_policy(spec)
        self.obs_norm: RunningMeanStd | None = obs_normaliser(self.policy)  # spec.obs_norm
        self.critic = build_critic(spec, cfg.hidden, self.obs_norm)
        # the running std of the discounted return, the reward's scale (reward_norm)
        self.return_stats = RunningMeanStd(())
        self.loss = ClipPPOLoss(self.policy, self.critic, clip_epsilon=cfg.clip_epsilon,
                                entropy_coeff=cfg.entropy_coeff, critic_coeff=cfg.critic_coeff,
                                loss_critic_type="l2", normalize_advantage=cfg.normalize_advantage)
        self.gae = GAE(gamma=cfg.gamma, lmbda=cfg.gae_lambda, value_network=self.critic,
                       average_gae=False)
        self.optim = torch.optim.Adam(self.loss.parameters(), lr=cfg.lr, eps=1e-5)
        self.total_updates = max(1, total_env_steps // cfg.rollout_steps) if total_env_steps else 0
        self.updates = 0  # iterations
        self.rollout: list[TensorDict] = []
        self.reward_version = 0  # newest reward-model version an update trained on (0: none yet)
        self.last_batch: TensorDict | None = None  # the rollout [C, T] of the last update, as trained on

    @classmethod
    def build(cls, env: gym.Env, cfg: LearnerConfig) -> "PPO":
        spec = spec_for_env(env, "ppo", cfg.ppo.hidden, obs_norm=cfg.ppo.obs_norm)
        return cls(spec, cfg.ppo, cfg.seed, cfg.total_env_steps)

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

    def reward_model_taken(self) -> None:
        """Nothing to do at once: the next update relabels the rollout (``relabel``) and refits the
        critic, judging from the rollout's ``reward_version``s."""

    def reward_scale(self) -> float:
        """What rewards are multiplied by before clipping: 1 / sqrt(var(G) + eps), 1 when off."""
        if not self.cfg.reward_norm:
            return 1.0
        return float(1.0 / (self.return_stats.var.clamp_min(0) + REWARD_EPS).sqrt())

    def _normalise_rewards(self, batch: TensorDict) -> None:
        """Merge the rollout's discounted returns into the return statistics, then scale and clip
        its rewards (in place)."""
        reward = batch["next", "reward"]
        self.return_stats.update(discounted_returns(reward, batch["next", "done"], self.cfg.gamma))
        scaled = (reward.to(torch.float64) * self.reward_scale()).clamp(-REWARD_CLIP, REWARD_CLIP)
        batch["next", "reward"] = scaled.to(reward.dtype)

    def _refit_critic(self, batch: TensorDict) -> float:
        """Critic-only epochs on the rollout: each recomputes GAE's value targets with the critic as
        it now is (the old critic's bootstraps are for the old reward), then fits them. Returns the
        mean critic loss."""
        n, total, steps = batch.numel(), 0.0, 0
        for _ in range(self.cfg.value_refit_epochs):
            with torch.no_grad():
                self.gae(batch)
            flat = batch.reshape(-1)
            order = torch.from_numpy(self.rng.permutation(n))
            for start in range(0, n, self.cfg.minibatch_size):
                mb = flat[order[start:start + self.cfg.minibatch_size]]
                loss = self.loss.loss_critic(mb)[0].mean()
                self.optim.zero_grad(set_to_none=True)  # the actor's grads stay None: Adam skips them
                loss.backward()
                nn.utils.clip_grad_norm_(self.loss.parameters(), self.cfg.max_grad_norm)
                self.optim.step()
                total += loss.item()
                steps += 1
        return total / max(steps, 1)

    def update(self, relabel=None) -> dict[str, float]:
        """One PPO iteration on the rollout (chunks of equal length T).

        ``relabel(batch)`` (given when the reward is a model) brings the rewards of the stacked
        rollout [C, T] up to the newest reward model first. Then the observation statistics take
        the rollout's observations, the rewards are normalised, the critic is refit if the reward
        model is newer than the last update's, and GAE and the clipped epochs run."""
        batch = torch.stack(self.rollout)  # [C, T]
        self.rollout = []
        if relabel is not None:
            batch = relabel(batch)
        version = int(batch["reward_version"].max())
        refit = self.cfg.value_refit_epochs > 0 and version > self.reward_version
        self.reward_version = max(self.reward_version, version)
        if self.obs_norm is not None:
            self.obs_norm.update(batch["observation"].reshape(-1, self.spec.obs_dim))
        if self.cfg.reward_norm:
            self._normalise_rewards(batch)
        if self.cfg.anneal_lr and self.total_updates:
            frac = max(0.0, 1.0 - self.updates / self.total_updates)
            for group in self.optim.param_groups:
                group["lr"] = frac * self.cfg.lr
        stats = {"loss/objective": 0.0, "loss/critic": 0.0, "loss/entropy": 0.0}
        extra = {"ppo/value_refit": float(refit), "ppo/reward_scale": self.reward_scale(),
                 "ppo/reward_version": float(self.reward_version),
                 "ppo/obs_norm_count": float(self.obs_norm.count) if self.obs_norm is not None else 0.0}
        if refit:
            extra["loss/critic_refit"] = self._refit_critic(batch)
        with torch.no_grad():
            self.gae(batch)
        self.last_batch = batch
        flat = batch.reshape(-1)
        n = flat.shape[0]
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
        return {**{k: v / max(steps, 1) for k, v in stats.items()}, **extra}
