"""Train a policy offline on a run's logged transitions: ``pbrl offline policy FILE --algo iql``.

The transitions come from the log's trajectory chunks (every actor, every policy version). For
iql and cql their rewards are the reward ensemble refit from the logged labels
(offline.reward.refit), or the environment's reward with ``--reward env``, and the policy
trains with torchrl's IQLLoss (or CQLLoss). ipl and cpl learn from the logged labels themselves,
with no reward model: IPL (Hejna & Sadigh 2023) is IQL whose Q-function is fit so that its implied
reward Q(s, a) - γ V(s') explains the preferences; CPL (Hejna et al. 2024) fits the policy alone,
a contrastive loss on α log π summed over each labeled segment. Either way the policy trains for a
number of gradient updates and is evaluated on the true reward, beside a random policy on the same
episodes. The refit and the policy's updates run on ``--device`` (default auto: CUDA where torch
sees it); the policy comes back to the CPU for its evaluation and ``--out``.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from tensordict import TensorDict
from torch import nn
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.modules import MLP, ValueOperator
from torchrl.objectives import CQLLoss, IQLLoss, SoftUpdate

from learner.evaluator import evaluate
from learner.rewards import add_episode_keys, label_with
from learner.sac import build_qvalue
from learner.transitions import chunk_to_transitions
from pbrl import devices, envs
from pbrl.config import ConfigError
from pbrl.log.reader import LogError, LogReader
from pbrl.nets import REWARD_MODELS
from pbrl.nets.policy import build_policy, spec_for_env
from pbrl.bus.schema import label_value, unpack
from pbrl.bus import topics as T

log = logging.getLogger(__name__)


@dataclass
class OfflinePolicyConfig:
    algo: str = "iql"
    updates: int = 20_000
    batch_size: int = 256
    hidden: list = field(default_factory=lambda: [256, 256])
    lr: float = 3e-4
    gamma: float = 0.99
    tau: float = 0.005
    expectile: float = 0.7           # IQL (Kostrikov et al.: 0.7 for locomotion)
    temperature: float = 3.0         # IQL's advantage temperature (inverse beta)
    cql_alpha: float = 5.0           # CQL's conservative weight
    # IPL (its V and policy use expectile, temperature, tau, gamma as IQL does)
    ipl_chi2: float = 0.5            # λ of the λ·r_Q² regulariser on implied rewards (authors' chi2_coeff)
    ipl_replay_weight: float = 0.5   # the logged transitions' share, the labeled segments' the rest, of
                                     # the value, regulariser and policy losses (authors: 0.5)
    ipl_pairs: int = 8               # labeled pairs per update, beside batch_size transitions (authors: 8)
    # CPL, by default its CPL-BC variant (λ 1, BC weight 1): on a few hundred labeled pairs CPL alone
    # (λ 0.5, no BC after the BC phase) collapsed below a random policy (Pendulum-v1, 2,000 updates:
    # -1209 against random -1067, CPL-BC -420; tests/test_offline_preference_policies.py's data set)
    cpl_alpha: float = 0.1           # α: the advantage is α log π(a|s) (authors: 0.1)
    cpl_bias: float = 1.0            # λ in (0, 1] on the dispreferred segment's score (authors: 0.5;
                                     # CPL-BC: 1)
    cpl_discount: float = 1.0        # γ of Σ_t γ^t α log π over a segment (the authors' code sums: 1)
    cpl_bc_fraction: float = 0.4     # leading share of the updates that is behaviour cloning alone, on
                                     # the logged transitions (authors: 200k of 500k steps)
    cpl_bc_weight: float = 1.0       # weight of that BC term beside the CPL loss afterwards (authors: 0;
                                     # 1 in their CPL-BC variant)
    cpl_pairs: int = 96              # labeled pairs per update, drawn with replacement (authors: 96)
    eval_episodes: int = 5
    seed: int = 0
    device: str = "auto"             # auto | cpu | cuda | cuda:N: where the updates run

    def __post_init__(self):
        if self.algo not in ALGORITHMS:
            raise ConfigError(f"offline policy algo {self.algo!r} must be one of {', '.join(ALGORITHMS)}")
        if not 0 < self.cpl_bias <= 1:
            raise ConfigError(f"offline policy cpl_bias {self.cpl_bias} must be in (0, 1]")
        if not 0 < self.cpl_discount <= 1:
            raise ConfigError(f"offline policy cpl_discount {self.cpl_discount} must be in (0, 1]")
        if not 0 <= self.cpl_bc_fraction < 1:
            raise ConfigError(f"offline policy cpl_bc_fraction {self.cpl_bc_fraction} must be in [0, 1)")
        if not 0 <= self.ipl_replay_weight <= 1:
            raise ConfigError(f"offline policy ipl_replay_weight {self.ipl_replay_weight} must be in [0, 1]")
        for key in ("ipl_chi2", "cpl_alpha", "cpl_bc_weight"):
            if getattr(self, key) < 0:
                raise ConfigError(f"offline policy {key} {getattr(self, key)} must be at least 0")
        for key in ("ipl_pairs", "cpl_pairs"):
            if getattr(self, key) < 1:
                raise ConfigError(f"offline policy {key} {getattr(self, key)} must be at least 1")
        devices.check(self.device, "offline policy device")


def logged_transitions(path: str) -> tuple[TensorDict, str]:
    """Every logged transition (torchrl layout, with each one's episode: a Preference Transformer
    rewards a step in its episode's context) and the env id."""
    parts, env_id = [], ""
    with LogReader(path) as log:
        for m in log.messages([T.TRAJ_ALL]):
            parts.append(add_episode_keys(chunk_to_transitions(m.msg, m.topic), m.msg))
            env_id = env_id or m.msg.env_id
    if not parts:
        raise LogError(f"{path} has no trajectory chunks (traj/*) to train on")
    return torch.cat(parts), env_id


@dataclass
class LabeledPairs:
    """A log's labeled segment pairs as tensors, side 0 the query's left segment, 1 its right:
    obs [P, 2, H, obs_dim], action [P, 2, H, act_dim], real [P, 2, H] (False on the steps the
    pool padded a short episode tail with), y [P] = P[left ≻ right], heldout [P] (the reward
    refit's split: reward_service.training.is_heldout on the query id)."""

    obs: torch.Tensor
    action: torch.Tensor
    real: torch.Tensor
    y: torch.Tensor
    heldout: torch.Tensor

    def __len__(self) -> int:
        return len(self.y)

    def select(self, rows: torch.Tensor) -> LabeledPairs:
        return LabeledPairs(self.obs[rows], self.action[rows], self.real[rows], self.y[rows], self.heldout[rows])

    def to(self, device: torch.device) -> LabeledPairs:
        return LabeledPairs(*(t.to(device) for t in (self.obs, self.action, self.real, self.y, self.heldout)))


def _real_steps(obs: np.ndarray, action: np.ndarray) -> np.ndarray:
    """Which steps of a segment are the episode's own: the pool pads a short tail by repeating its
    final step, so trailing exact repeats of (obs, action) are padding (bool [H])."""
    n = len(obs)
    while n > 1 and np.array_equal(obs[n - 1], obs[n - 2]) and np.array_equal(action[n - 1], action[n - 2]):
        n -= 1
    return np.arange(len(obs)) < n


def logged_pairs(path: str) -> LabeledPairs:
    """Every logged query with an accepted label that states a preference or a tie (skips left out),
    held out as the reward refit holds it out (the run's reward_service.heldout_fraction)."""
    from offline.reward import service_config
    from pbrl.log.labels import read_labels
    from reward_service.training import is_heldout

    logged = read_labels(path)
    fraction = service_config(path, {}, "cpu").heldout_fraction
    obs, action, real, y, heldout = [], [], [], [], []
    for qid, query in logged.queries.items():
        value = label_value(logged.choices[qid]) if qid in logged.choices else None
        if value is None:
            continue
        sides = [(unpack(seg.obs, "obs"), unpack(seg.action, "action")) for seg in (query.left, query.right)]
        if sides[0][0].shape != sides[1][0].shape:
            raise LogError(f"{path}: query {qid} pairs segments of {len(sides[0][0])} and {len(sides[1][0])} steps")
        obs.append(np.stack([o.reshape(len(o), -1) for o, _ in sides]))
        action.append(np.stack([a.reshape(len(a), -1) for _, a in sides]))
        real.append(np.stack([_real_steps(o, a) for o, a in sides]))
        y.append(value)
        heldout.append(is_heldout(qid, fraction))
    if len(y) < 2:
        raise LogError(f"{path}: {len(y)} labeled pairs; ipl and cpl need at least 2")
    if len({o.shape for o in obs}) > 1:
        raise LogError(f"{path}: the labeled segments differ in length ({sorted({len(o[0]) for o in obs})} steps)")
    heldout = np.asarray(heldout, bool)
    if heldout.all():   # as the refit: at least one label is trained on
        heldout[:] = False
    return LabeledPairs(torch.as_tensor(np.stack(obs), dtype=torch.float32),
                        torch.as_tensor(np.stack(action), dtype=torch.float32),
                        torch.as_tensor(np.stack(real)), torch.as_tensor(y, dtype=torch.float32),
                        torch.as_tensor(heldout))


def ipl_preference_loss(rewards: torch.Tensor, valid: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Bradley–Terry on implied rewards: ``rewards`` [E, P, 2, T] (one per Q-network), summed over
    the ``valid`` [P, 2, T] steps of each segment; ``y`` [P] = P[left ≻ right]. The mean BCE over
    the Q-networks and pairs, each Q-network explaining the labels on its own (as the authors)."""
    returns = (rewards * valid).sum(-1)
    logits = returns[..., 0] - returns[..., 1]
    return F.binary_cross_entropy_with_logits(logits, y.expand_as(logits))


def cpl_loss(log_prob: torch.Tensor, real: torch.Tensor, y: torch.Tensor, alpha: float, bias: float,
             discount: float = 1.0) -> torch.Tensor:
    """CPL's loss on ``log_prob`` [P, 2, H] = log π(a_t|s_t) of each pair's segments (masked by
    ``real`` [P, 2, H]): with A(σ) = Σ_t γ^t α log π, -log P[σ⁺ ≻ σ⁻] where
    P = exp A(σ⁺) / (exp A(σ⁺) + exp λA(σ⁻)), λ = ``bias``; a tie (y = 0.5) counts each way half."""
    weights = discount ** torch.arange(log_prob.shape[-1], device=log_prob.device, dtype=log_prob.dtype)
    score = alpha * (log_prob * real * weights).sum(-1)
    left, right = score[:, 0], score[:, 1]
    return (-y * F.logsigmoid(left - bias * right) - (1 - y) * F.logsigmoid(right - bias * left)).mean()


def _q_values(loss: IQLLoss, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """Q(s, a) of each of the loss's Q-networks (its trained parameters): [E, N]."""
    td = TensorDict({"observation": obs, "action": action}, batch_size=[len(obs)])
    out = []
    for params in loss.qvalue_network_params.unbind(0):
        with params.to_module(loss.qvalue_network):
            out.append(loss.qvalue_network(td.clone(False))["state_action_value"].squeeze(-1))
    return torch.stack(out)


def _state_values(loss: IQLLoss, obs: torch.Tensor) -> torch.Tensor:
    td = TensorDict({"observation": obs}, batch_size=[len(obs)])
    with loss.value_network_params.to_module(loss.value_network):
        return loss.value_network(td)[loss.tensor_keys.value].squeeze(-1)


def _segment_steps(pairs: LabeledPairs) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """IPL's steps of labeled segments, each with its s': the segment's own next observation, so
    the first H - 1 steps (as the authors; the last step's s' is not in the segment, and a segment
    never crosses an episode's end). obs, action, next obs [P, 2, H - 1, ...], valid [P, 2, H - 1]."""
    return (pairs.obs[:, :, :-1], pairs.action[:, :, :-1], pairs.obs[:, :, 1:], pairs.real[:, :, 1:])


def implied_rewards(loss: IQLLoss, cfg: OfflinePolicyConfig, obs: torch.Tensor, action: torch.Tensor,
                    next_obs: torch.Tensor, not_done: torch.Tensor | float = 1.0) -> torch.Tensor:
    """r_Q(s, a) = Q(s, a) - γ V(s') for each Q-network ([E, N]), V without gradient and clipped to
    ±1 / (λ (1 - γ)), the range the λ·r² regulariser bounds Q to (the authors' target clipping)."""
    with torch.no_grad():
        next_v = _state_values(loss, next_obs)
        if cfg.ipl_chi2 > 0 and cfg.gamma < 1:
            limit = 1.0 / (cfg.ipl_chi2 * (1 - cfg.gamma))
            next_v = next_v.clamp(-limit, limit)
    return _q_values(loss, obs, action) - cfg.gamma * not_done * next_v


def _flat(x: torch.Tensor) -> torch.Tensor:
    return x.reshape(-1, x.shape[-1])


def ipl_losses(loss: IQLLoss, cfg: OfflinePolicyConfig, batch: TensorDict, pairs: LabeledPairs) -> dict:
    """One IPL update's losses on ``batch`` (logged transitions) and ``pairs`` (labeled pairs):
    IQL's value and policy losses (torchrl's IQLLoss.value_loss / actor_loss) and, in place of its
    TD loss, the preference loss on implied rewards plus λ·r_Q² on both kinds of data."""
    w = cfg.ipl_replay_weight
    obs, action, next_obs, valid = _segment_steps(pairs)
    rewards = implied_rewards(loss, cfg, _flat(obs), _flat(action), _flat(next_obs))
    rewards = rewards.view(-1, *valid.shape)
    not_done = 1.0 - batch["next", "terminated"].squeeze(-1).float()
    replay_rewards = implied_rewards(loss, cfg, batch["observation"], batch["action"],
                                     batch["next", "observation"], not_done)
    mask = valid.expand_as(rewards)
    regulariser = cfg.ipl_chi2 * ((1 - w) * rewards.square()[mask].mean() + w * replay_rewards.square().mean())
    steps = valid.flatten()
    labeled = TensorDict({"observation": _flat(obs)[steps], "action": _flat(action)[steps]},
                         batch_size=[int(steps.sum())])
    return {"loss_preference": ipl_preference_loss(rewards, valid, pairs.y),
            "loss_implied_reward": regulariser,
            "loss_value": (1 - w) * loss.value_loss(labeled)[0] + w * loss.value_loss(batch)[0],
            "loss_actor": (1 - w) * loss.actor_loss(labeled)[0] + w * loss.actor_loss(batch)[0]}


def _log_prob(policy, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """log π(a|s) over any leading shape of ``obs`` [..., obs_dim] and ``action`` [..., act_dim]."""
    lead = obs.shape[:-1]
    td = TensorDict({"observation": _flat(obs)}, batch_size=[lead.numel()])
    return policy.get_dist(td).log_prob(_flat(action)).view(lead)


def _accuracy(logits: torch.Tensor, y: torch.Tensor) -> float:
    decided = y != 0.5
    if not decided.any():
        return math.nan
    return float(((logits[decided] > 0) == (y[decided] > 0.5)).float().mean())


def iql_loss(cfg: OfflinePolicyConfig, spec, policy, device: torch.device) -> IQLLoss:
    """The IQL loss of ``policy`` (already on ``device``), its critics built there too, so that the
    loss shares the policy's parameters."""
    qvalue = build_qvalue(spec, cfg.hidden).to(device)
    value = ValueOperator(MLP(in_features=spec.obs_dim, out_features=1, num_cells=cfg.hidden,
                              activation_class=nn.ReLU), in_keys=["observation"]).to(device)
    loss = IQLLoss(policy, qvalue, value, num_qvalue_nets=2, loss_function="l2",
                   temperature=cfg.temperature, expectile=cfg.expectile, deactivate_vmap=True)
    loss.make_value_estimator(gamma=cfg.gamma)
    return loss.to(device)


def cql_loss(cfg: OfflinePolicyConfig, spec, policy, device: torch.device) -> CQLLoss:
    """The CQL loss of ``policy`` (already on ``device``), as :func:`iql_loss`."""
    loss = CQLLoss(policy, build_qvalue(spec, cfg.hidden).to(device), loss_function="l2", alpha_init=1.0,
                   with_lagrange=False, min_q_weight=cfg.cql_alpha, deactivate_vmap=True)
    loss.make_value_estimator(gamma=cfg.gamma)
    return loss.to(device)


class _CriticUpdates:
    """A torchrl loss with critics (a subclass's ``make_loss(cfg, spec, policy, device)``) on the
    logged transitions: one gradient update per call, target critics soft-updated.

    Every offline algorithm is a class built as ``(cfg, spec, policy, device, pairs)`` and called
    as ``update(i, batch) -> losses``; one that learns from the labels directly (``from_labels``:
    no reward model, no --reward) takes ``pairs`` and scores held-out pairs with ``pair_logits``."""

    from_labels = False

    def __init__(self, cfg: OfflinePolicyConfig, spec, policy, device: torch.device, pairs: LabeledPairs | None):
        self.cfg, self.pairs = cfg, pairs
        self.loss = self.make_loss(cfg, spec, policy, device)
        self.target = SoftUpdate(self.loss, tau=cfg.tau)
        self.optim = torch.optim.Adam(self.loss.parameters(), lr=cfg.lr)
        self.generator = torch.Generator().manual_seed(cfg.seed)

    def losses(self, batch: TensorDict) -> dict:
        return self.loss(batch)

    def __call__(self, i: int, batch: TensorDict) -> dict:
        out = self.losses(batch)
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        self.optim.zero_grad(set_to_none=True)
        total.backward()
        self.optim.step()
        self.target.step()
        return out


class _IQLUpdates(_CriticUpdates):
    make_loss = staticmethod(iql_loss)


class _CQLUpdates(_CriticUpdates):
    make_loss = staticmethod(cql_loss)


class _IPLUpdates(_CriticUpdates):
    """IPL: IQL's value and policy losses, the preference loss on implied rewards for Q (IQL's
    TD loss left unused)."""

    from_labels = True
    make_loss = staticmethod(iql_loss)

    def losses(self, batch: TensorDict) -> dict:
        rows = torch.randint(len(self.pairs), (self.cfg.ipl_pairs,), generator=self.generator)
        return ipl_losses(self.loss, self.cfg, batch, self.pairs.select(rows.to(self.pairs.y.device)))

    def pair_logits(self, pairs: LabeledPairs) -> torch.Tensor:
        """The learned preference of each pair, left over right, as a logit (unbiased): the summed
        implied rewards, mean over the Q-networks."""
        with torch.no_grad():
            obs, action, next_obs, valid = _segment_steps(pairs)
            r = implied_rewards(self.loss, self.cfg, _flat(obs), _flat(action), _flat(next_obs)).mean(0)
            score = (r.view(valid.shape) * valid).sum(-1)
        return score[:, 0] - score[:, 1]


class _CPLUpdates:
    """CPL: behaviour cloning on the logged transitions for the first cpl_bc_fraction of the
    updates, then the CPL loss on labeled pairs (plus cpl_bc_weight times the BC loss), with a
    fresh optimiser from the switch on (as the authors). No critic: the policy alone scores pairs."""

    from_labels = True

    def __init__(self, cfg: OfflinePolicyConfig, spec, policy, device: torch.device, pairs: LabeledPairs):
        self.cfg, self.policy, self.pairs = cfg, policy, pairs
        self.bc_updates = int(cfg.cpl_bc_fraction * cfg.updates)
        self.optim = torch.optim.Adam(policy.parameters(), lr=cfg.lr)
        self.generator = torch.Generator().manual_seed(cfg.seed)

    def pair_logits(self, pairs: LabeledPairs) -> torch.Tensor:
        """The learned preference of each pair, left over right, as a logit (unbiased): the summed
        α log π."""
        cfg = self.cfg
        with torch.no_grad():
            weights = cfg.cpl_discount ** torch.arange(pairs.obs.shape[2], device=pairs.obs.device)
            score = cfg.cpl_alpha * (_log_prob(self.policy, pairs.obs, pairs.action) * pairs.real * weights).sum(-1)
        return score[:, 0] - score[:, 1]

    def __call__(self, i: int, batch: TensorDict) -> dict:
        cfg = self.cfg
        if i == self.bc_updates > 0:
            self.optim = torch.optim.Adam(self.policy.parameters(), lr=cfg.lr)
        out, total = {}, 0.0
        if i < self.bc_updates or cfg.cpl_bc_weight:
            out["loss_bc"] = -_log_prob(self.policy, batch["observation"], batch["action"]).mean()
            total = out["loss_bc"] * (1.0 if i < self.bc_updates else cfg.cpl_bc_weight)
        if i >= self.bc_updates:
            rows = torch.randint(len(self.pairs), (cfg.cpl_pairs,), generator=self.generator)
            pairs = self.pairs.select(rows.to(self.pairs.y.device))
            out["loss_cpl"] = cpl_loss(_log_prob(self.policy, pairs.obs, pairs.action), pairs.real, pairs.y,
                                       cfg.cpl_alpha, cfg.cpl_bias, cfg.cpl_discount)
            total = total + out["loss_cpl"]
        self.optim.zero_grad(set_to_none=True)
        total.backward()
        self.optim.step()
        return out


# --algo name -> its updates
ALGORITHMS: dict[str, type] = {"iql": _IQLUpdates, "cql": _CQLUpdates, "ipl": _IPLUpdates, "cpl": _CPLUpdates}


def train(path: str, cfg: OfflinePolicyConfig, reward_model=None) -> dict:
    """Fit the policy on ``cfg.device``; returns its evaluation (true reward) beside a random
    policy's, and the policy (on the CPU). ipl and cpl read the log's labels themselves and take no
    reward model; their ``labels`` are the pairs trained on, ``heldout_accuracy`` the learned
    preference's on the held-out ones (None for iql and cql, whose reward model is scored by its
    refit)."""
    algorithm = ALGORITHMS[cfg.algo]
    preference = algorithm.from_labels
    if preference and reward_model is not None:
        raise ConfigError(f"offline {cfg.algo} learns from the log's labels directly: it takes no reward model")
    device = devices.resolve(cfg.device, "offline policy device")
    torch.manual_seed(cfg.seed)
    data, env_id = logged_transitions(path)
    if reward_model is not None:
        label_with(reward_model, data)
    env = envs.make(env_id)
    spec = spec_for_env(env, "sac", cfg.hidden)
    if spec.discrete:
        raise LogError(f"offline {cfg.algo} needs continuous actions; {env_id} has discrete ones")
    low, high = np.asarray(spec.action_low), np.asarray(spec.action_high)
    margin = 1e-4 * (high - low)   # a TanhNormal's log-prob is -inf exactly at the bounds
    lo = torch.as_tensor(low + margin, dtype=torch.float32)
    hi = torch.as_tensor(high - margin, dtype=torch.float32)
    data["action"] = data["action"].clamp(lo, hi)
    pairs = heldout = None
    if preference:
        labeled = logged_pairs(path)
        if labeled.obs.shape[-1] != spec.obs_dim or labeled.action.shape[-1] != spec.act_dim:
            raise LogError(f"{path}: the labeled segments' obs/action sizes {labeled.obs.shape[-1]}/"
                           f"{labeled.action.shape[-1]} are not {env_id}'s {spec.obs_dim}/{spec.act_dim}")
        labeled.action = labeled.action.clamp(lo, hi)
        labeled = labeled.to(device)
        pairs, heldout = labeled.select(~labeled.heldout), labeled.select(labeled.heldout)
    policy = build_policy(spec).to(device)
    update = algorithm(cfg, spec, policy, device, pairs)
    buffer = ReplayBuffer(storage=LazyTensorStorage(data.shape[0], device=device), batch_size=cfg.batch_size,
                          generator=torch.Generator().manual_seed(cfg.seed))
    buffer.extend(data.select("observation", "action", ("next", "observation"), ("next", "reward"),
                              ("next", "done"), ("next", "terminated")))
    started = time.monotonic()
    for i in range(cfg.updates):
        out = update(i, buffer.sample())
        if (i + 1) % 2000 == 0:
            log.info("%s update %d/%d: %s", cfg.algo, i + 1, cfg.updates,
                     ", ".join(f"{k} {v.item():.3f}" for k, v in out.items() if k.startswith("loss_")))
    seconds = time.monotonic() - started
    accuracy = None
    if preference:
        accuracy = _accuracy(update.pair_logits(heldout), heldout.y) if len(heldout) else math.nan
    policy = policy.to("cpu")   # evaluation and PolicyWeights take a CPU policy
    returned, _, _ = evaluate(policy, env_id, cfg.eval_episodes, seed=20_000 + cfg.seed)
    return {"env": env_id, "transitions": int(data.shape[0]), "updates": cfg.updates,
            "train_seconds": round(seconds, 1), "eval_return": returned,
            "random_return": evaluate(None, env_id, cfg.eval_episodes, 20_000 + cfg.seed)[0],
            "policy": policy, "spec": spec, "labels": len(pairs) if preference else None,
            "heldout": len(heldout) if preference else None, "heldout_accuracy": accuracy}


def main(argv: list[str] | None = None) -> int:
    import argparse

    from pbrl.config import from_dict, parse_overrides
    from pbrl.nets.policy import to_message
    from pbrl.bus.schema import encode

    p = argparse.ArgumentParser(prog="pbrl offline policy", description=__doc__)
    p.add_argument("file", help="a run folder or its log file (all segments are read)")
    p.add_argument("--algo", choices=tuple(ALGORITHMS), help="iql (default), cql: on a refit or the env reward; "
                                                 "ipl, cpl: on the log's labels, no reward model")
    p.add_argument("--updates", type=int, help="gradient updates (default 20000)")
    p.add_argument("--reward", choices=("model", "env"),
                   help="iql and cql: model: relabel with the reward model refit from the log (default); "
                        "env: the env reward")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a key: hidden, batch_size, lr, expectile, temperature, cql_alpha, ipl_chi2, "
                        "cpl_alpha, cpl_bias, cpl_bc_fraction, ...")
    p.add_argument("--reward-model", choices=sorted(REWARD_MODELS),
                   help="iql and cql: the refit reward model, the run's reward_service.model unless given "
                        "(mlp: the MLP ensemble; transformer: the Preference Transformer)")
    p.add_argument("--out", help="write the policy (PolicyWeights) to this file")
    p.add_argument("--device", help="auto (default: CUDA if torch sees one), cpu, cuda or cuda:N: "
                                    "where the reward refit and the policy's updates run")
    args = p.parse_args(argv)
    values = parse_overrides(args.set)
    values.update({k: v for k, v in (("algo", args.algo), ("updates", args.updates), ("device", args.device))
                   if v is not None})
    cfg = from_dict(OfflinePolicyConfig, values, "offline policy")
    from_labels = ALGORITHMS[cfg.algo].from_labels
    if from_labels and (args.reward is not None or args.reward_model is not None):
        flag = f"--reward {args.reward}" if args.reward is not None else f"--reward-model {args.reward_model}"
        p.error(f"{flag} does not apply to --algo {cfg.algo}: it learns from the log's "
                f"labels directly, with no reward (model or env); leave {flag.split()[0]} out")
    devices.resolve(cfg.device, "--device")   # refused before the log is read
    model = None
    if not from_labels and args.reward != "env":
        from offline.reward import refit, service_config

        fitted = refit(args.file, service_config(
            args.file, {"model": args.reward_model} if args.reward_model else {}, cfg.device))
        print("\n".join(fitted.lines()))
        model = fitted.model
    result = train(args.file, cfg, model)
    if from_labels:
        source = f"{result['labels']} labeled pairs, no reward model"
        if result["heldout"]:
            source += f"; held-out preference accuracy {result['heldout_accuracy']:.3f} on {result['heldout']}"
    else:
        source = "refit reward model" if model else "env reward"
    print(f"{cfg.algo} on {result['transitions']:,} logged transitions of {result['env']} "
          f"({source}), {cfg.updates:,} updates in "
          f"{result['train_seconds']} s: eval return {result['eval_return']:.1f} "
          f"(random policy {result['random_return']:.1f})")
    if args.out:
        with open(args.out, "wb") as f:
            f.write(encode(to_message(result["policy"], result["spec"], 1)))
        print(f"policy written to {args.out}")
    return 0
