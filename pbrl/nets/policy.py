"""The policy network, shared by the actors (inference) and the learner (training).

A policy is a torchrl ``ProbabilisticActor`` reading ``observation`` and writing ``action`` (and
``action_log_prob``), built from a :class:`PolicySpec` that travels as JSON in every
``PolicyWeights`` message, so an actor rebuilds exactly the learner's network. The spec names its
learner; pbrl.algorithms says which of the ``NETWORKS`` that learner's policy is:

- squashed_gaussian (SAC): MLP -> (loc, scale) -> TanhNormal squashed into the action bounds.
- gaussian (PPO, continuous actions): MLP -> loc, state-independent scale -> IndependentNormal
  (the env clips to its bounds, as CleanRL's PPO does).
- categorical (PPO, discrete actions): MLP -> logits -> Categorical.

With ``obs_norm`` in the spec, the net's first layer is a :class:`RunningMeanStd` that
standardises the observation with running statistics (CleanRL's NormalizeObservation, clipped to
±10). Its statistics are buffers of the policy module, so they are in ``state_dict()`` and travel
with the weights: an actor acts with the learner's statistics. The learner (PPO) updates them
between updates; :func:`obs_normaliser` finds the module so a critic can share it.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from typing import Callable

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import MLP, IndependentNormal, NormalParamExtractor, ProbabilisticActor, TanhNormal

from pbrl.algorithms import discrete_learners, policy_learner
from pbrl.bus import schema as S


@dataclass
class PolicySpec:
    algo: str
    obs_dim: int
    act_dim: int               # action size; for discrete actions, the number of actions
    discrete: bool = False
    hidden: list[int] = field(default_factory=lambda: [256, 256])
    action_low: list[float] = field(default_factory=list)
    action_high: list[float] = field(default_factory=list)
    obs_norm: bool = False     # a running observation normaliser before the net (its stats travel)

    def to_json(self) -> str:
        fields = asdict(self)
        if not self.obs_norm:  # a spec without normaliser reads exactly as before the key existed
            del fields["obs_norm"]
        return json.dumps(fields, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> "PolicySpec":
        return cls(**json.loads(text))


def spec_for_env(env: gym.Env, algo: str, hidden: list[int], obs_norm: bool = False) -> PolicySpec:
    learner = policy_learner(algo)
    obs_space, act_space = env.observation_space, env.action_space
    if not isinstance(obs_space, gym.spaces.Box):
        raise ValueError(f"observation space {obs_space} is not a Box: pbrl needs vector observations")
    obs_dim = int(np.prod(obs_space.shape))
    if isinstance(act_space, gym.spaces.Discrete):
        if not learner.discrete_actions:
            raise ValueError(f"{algo.upper()} needs continuous actions; {env.spec.id if env.spec else env} "
                             f"has {act_space}: use --algo {' or '.join(discrete_learners())}")
        return PolicySpec(algo, obs_dim, int(act_space.n), True, list(hidden), obs_norm=obs_norm)
    if not isinstance(act_space, gym.spaces.Box):
        raise ValueError(f"action space {act_space} is neither Box nor Discrete")
    return PolicySpec(algo, obs_dim, int(np.prod(act_space.shape)), False, list(hidden),
                      [float(x) for x in act_space.low.reshape(-1)],
                      [float(x) for x in act_space.high.reshape(-1)], obs_norm=obs_norm)


class RunningMeanStd(nn.Module):
    """Running mean and (population) variance of a stream of batches, and the standardisation
    ``clip((x - mean) / sqrt(var + eps), -clip, clip)`` (CleanRL's NormalizeObservation: eps 1e-8,
    clip 10; gymnasium's RunningMeanStd merge of batch moments, Chan et al.).

    The statistics are float64 buffers (``mean``, ``var``, ``count``), so they are part of
    ``state_dict()``. ``count`` starts at 0 (CleanRL's 1e-4 only guards a division; an empty batch
    is skipped here), so after any updates mean/var are exactly those of all the samples fed.
    Before the first update (mean 0, var 1) the forward is the identity up to the clip. ``forward``
    never changes the statistics: only :meth:`update` does."""

    def __init__(self, shape: int | tuple[int, ...] = (), clip: float = 10.0, eps: float = 1e-8):
        super().__init__()
        shape = (shape,) if isinstance(shape, int) else tuple(shape)
        self.clip = float(clip)
        self.eps = float(eps)
        self.register_buffer("mean", torch.zeros(shape, dtype=torch.float64))
        self.register_buffer("var", torch.ones(shape, dtype=torch.float64))
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        """Merge the samples ``x`` [N, *shape] into the statistics (in place)."""
        x = torch.as_tensor(x).to(torch.float64).reshape(-1, *self.mean.shape)
        n = x.shape[0]
        if n == 0:
            return
        batch_mean, batch_var = x.mean(0), x.var(0, unbiased=False)
        delta = batch_mean - self.mean
        total = self.count + n
        m2 = self.var * self.count + batch_var * n + delta.square() * self.count * n / total
        self.mean.add_(delta * n / total)
        self.var.copy_(m2 / total)
        self.count.fill_(total)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        mean = self.mean.to(x.dtype)
        std = (self.var.clamp_min(0) + self.eps).sqrt().to(x.dtype)  # a received var < 0 cannot NaN
        return ((x - mean) / std).clamp(-self.clip, self.clip)


def obs_normaliser(module: nn.Module) -> RunningMeanStd | None:
    """The observation normaliser inside a policy (or critic) built with ``obs_norm``, else None."""
    return next((m for m in module.modules() if isinstance(m, RunningMeanStd)), None)


def _normalised(spec: PolicySpec, net: nn.Module) -> nn.Module:
    return nn.Sequential(RunningMeanStd(spec.obs_dim), net) if spec.obs_norm else net


class _StateIndependentScale(nn.Module):
    """loc from the trunk; scale = exp(log_std), one learned number per action dimension."""

    def __init__(self, trunk: nn.Module, act_dim: int):
        super().__init__()
        self.trunk = trunk
        self.log_std = nn.Parameter(torch.zeros(act_dim))

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        loc = self.trunk(obs)
        return loc, self.log_std.exp().expand_as(loc)


def _categorical(spec: PolicySpec) -> ProbabilisticActor:
    net = MLP(in_features=spec.obs_dim, out_features=spec.act_dim, num_cells=spec.hidden,
              activation_class=nn.Tanh)
    module = TensorDictModule(_normalised(spec, net), in_keys=["observation"], out_keys=["logits"])
    return ProbabilisticActor(module, in_keys=["logits"], out_keys=["action"],
                              distribution_class=torch.distributions.Categorical,
                              return_log_prob=True)


def _squashed_gaussian(spec: PolicySpec) -> ProbabilisticActor:
    low = torch.tensor(spec.action_low, dtype=torch.float32)
    high = torch.tensor(spec.action_high, dtype=torch.float32)
    net = nn.Sequential(
        MLP(in_features=spec.obs_dim, out_features=2 * spec.act_dim, num_cells=spec.hidden,
            activation_class=nn.ReLU),
        NormalParamExtractor(),
    )
    module = TensorDictModule(_normalised(spec, net), in_keys=["observation"], out_keys=["loc", "scale"])
    return ProbabilisticActor(module, in_keys=["loc", "scale"], distribution_class=TanhNormal,
                              distribution_kwargs={"low": low, "high": high},
                              return_log_prob=True)


def _gaussian(spec: PolicySpec) -> ProbabilisticActor:
    trunk = MLP(in_features=spec.obs_dim, out_features=spec.act_dim, num_cells=spec.hidden,
                activation_class=nn.Tanh)
    module = TensorDictModule(_StateIndependentScale(_normalised(spec, trunk), spec.act_dim),
                              in_keys=["observation"], out_keys=["loc", "scale"])
    return ProbabilisticActor(module, in_keys=["loc", "scale"], distribution_class=IndependentNormal,
                              return_log_prob=True)


# network kind (pbrl.algorithms' PolicyLearner.network, .discrete_network) -> its builder
NETWORKS: dict[str, Callable[[PolicySpec], ProbabilisticActor]] = {
    "squashed_gaussian": _squashed_gaussian,
    "gaussian": _gaussian,
    "categorical": _categorical,
}


def build_policy(spec: PolicySpec) -> ProbabilisticActor:
    """The network of ``spec``'s learner for its kind of actions; ValueError for a learner that
    has none for them."""
    kind = policy_learner(spec.algo).network_for(spec.discrete)
    if not kind:
        raise ValueError(f"{spec.algo} has no policy network for discrete actions")
    return NETWORKS[kind](spec)


def act(policy: ProbabilisticActor, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Actions and their log-probabilities for a batch of observations [N, obs_dim].

    Samples or takes the mode according to torchrl's current exploration type."""
    with torch.no_grad():
        td = policy(TensorDict({"observation": torch.as_tensor(obs, dtype=torch.float32)},
                               batch_size=[obs.shape[0]]))
    return td["action"].numpy(), td["action_log_prob"].numpy()


def to_message(policy: nn.Module, spec: PolicySpec, version: int, **fields) -> S.PolicyWeights:
    """The policy's weights (on any device) as a PolicyWeights message."""
    return state_message({k: v.detach().cpu() for k, v in policy.state_dict().items()}, spec, version, **fields)


def state_message(state: dict[str, torch.Tensor], spec: PolicySpec, version: int, **fields) -> S.PolicyWeights:
    """A PolicyWeights message of a state dict already in host memory."""
    msg = S.PolicyWeights(version=version, algo=spec.algo, spec_json=spec.to_json(), **fields)
    S.pack_named({k: v.numpy() for k, v in state.items()}, msg.tensors)
    return msg


def from_message(msg: S.PolicyWeights, policy: nn.Module | None = None) -> tuple[nn.Module, PolicySpec]:
    """Rebuild (or update in place) a policy from a PolicyWeights message. Raises ValueError, and
    leaves ``policy`` as it was, when the tensors do not fit the network."""
    spec = PolicySpec.from_json(msg.spec_json)
    policy = policy if policy is not None else build_policy(spec)
    tensors = {k: torch.from_numpy(np.array(v)) for k, v in S.unpack_named(msg.tensors).items()}
    expected = policy.state_dict()
    if set(tensors) != set(expected):
        raise ValueError(f"policy weights v{msg.version}: tensors {sorted(tensors)[:6]} do not match "
                         f"the network's {sorted(expected)[:6]}")
    for name, value in tensors.items():
        if value.shape != expected[name].shape or value.dtype != expected[name].dtype:
            raise ValueError(f"policy weights v{msg.version}: {name} is {value.dtype} {list(value.shape)}, "
                             f"the network needs {expected[name].dtype} {list(expected[name].shape)}")
    policy.load_state_dict(tensors)
    return policy, spec
