"""The reward model kinds: what every kind is to the fit, the service and the learner
(:class:`RewardModel`), the registry of kinds (:func:`register`), and the one snapshot writer
(:func:`snapshot_of`) and reader (:func:`model_from_snapshot`, :meth:`RewardModel.from_snapshot`).

A kind is one module whose class subclasses :class:`RewardModel` and registers itself:

    @register("mlp", "mlp_ensemble")          # reward_service.model's name, the snapshot's kind
    class RewardEnsemble(RewardModel): ...

The built-in kinds are pbrl.nets.reward (the MLP ensemble, the only one the bus carries) and
pbrl.nets.preference_transformer (offline refits). A kind is known once its module is imported;
this module imports none of them, so that each can import it.

A snapshot (``RewardModelSnapshot``) holds the model's spec as JSON (its ``kind`` and sizes), its
tensors (state_dict, CPU float32) and bookkeeping: version, output normaliser, labels, held-out
accuracy. The reader dispatches on the spec's ``kind``.
"""

from __future__ import annotations

import abc
import importlib
import json
import math
from typing import ClassVar

import numpy as np
import torch
from torch import Tensor, nn

from pbrl.bus import topics as T
from pbrl.bus.schema import RewardModelSnapshot, pack_named, unpack_named
from pbrl.nets import REWARD_MODELS


def _tensor(x) -> Tensor:
    if isinstance(x, np.ndarray) and not x.flags.writeable:
        x = x.copy()  # torch warns on read-only arrays, such as those unpacked from a message
    return torch.as_tensor(x)


def flat_inputs(obs, act, state_only: bool, lead: int = 1) -> Tensor:
    """Net inputs [*lead_shape, D] float32: each step's obs, then (unless ``state_only``) its action,
    flattened after the ``lead`` leading dims. No size checks: :meth:`RewardModel.inputs` checks
    against a model, this serves data that has none yet (labelled pairs, candidate features)."""
    o = _tensor(obs)
    lead_shape = o.shape[:lead]
    o = o.reshape(*lead_shape, math.prod(o.shape[lead:])).to(torch.float32)
    if state_only:
        return o
    a = _tensor(act)
    return torch.cat([o, a.reshape(*lead_shape, math.prod(a.shape[lead:])).to(torch.float32)], dim=-1)


class RewardModel(nn.Module, abc.ABC):
    """An ensemble of ``members`` reward nets over steps of ``input_dim`` inputs: an observation's
    ``obs_dim`` (flattened), then, unless ``state_only``, an action's ``act_dim``, standardised
    with the ``in_mean``/``in_std`` buffers; and the bookkeeping a snapshot carries. The served
    reward is (raw - norm_mean) / norm_std.

    A kind defines :meth:`spec` (its ``kind`` and sizes), :meth:`from_spec`, :meth:`from_config`,
    :meth:`step_rewards` and :meth:`segment_returns`; :func:`register` names it. ``name`` and
    ``kind`` are set by :func:`register`."""

    name: ClassVar[str]   # reward_service.model
    kind: ClassVar[str]   # the "kind" of its snapshots' spec

    def __init__(self, obs_dim: int, act_dim: int, members: int, state_only: bool):
        super().__init__()
        self.obs_dim = int(obs_dim)
        self.act_dim = int(act_dim)
        self.members = int(members)
        self.state_only = bool(state_only)
        self.input_dim = self.obs_dim + (0 if self.state_only else self.act_dim)
        self.register_buffer("in_mean", torch.zeros(self.input_dim))
        self.register_buffer("in_std", torch.ones(self.input_dim))
        self.version = 0
        self.norm_mean = 0.0
        self.norm_std = 1.0
        self.num_labels = 0
        self.heldout_accuracy = float("nan")

    @property
    def device(self) -> torch.device:
        return self.in_mean.device

    # ------------------------------------------------------------------ what a kind defines

    @abc.abstractmethod
    def spec(self) -> dict:
        """The JSON-able description a snapshot carries: ``kind`` and the sizes :meth:`from_spec` takes."""

    @classmethod
    @abc.abstractmethod
    def from_spec(cls, spec: dict, generator: torch.Generator | None = None) -> "RewardModel":
        """A newly initialised model of these sizes; KeyError or TypeError when the spec lacks or
        garbles one."""

    @classmethod
    @abc.abstractmethod
    def from_config(cls, cfg, obs_dim: int, act_dim: int, segment_length: int,
                    generator: torch.Generator | None = None) -> "RewardModel":
        """A newly initialised model as a ``RewardServiceConfig`` sizes it, for segments of up to
        ``segment_length`` steps."""

    @abc.abstractmethod
    def step_rewards(self, x: Tensor) -> Tensor:
        """Raw per-step rewards of segments: x [N, H, input_dim] (shared) or [K, N, H, input_dim]
        (member k sees x[k]) -> [K, N, H], on the model's device."""

    @abc.abstractmethod
    def segment_returns(self, x: Tensor, mask: Tensor | None = None) -> Tensor:
        """What the Bradley-Terry model compares, per member: x [N, H, input_dim] or
        [K, N, H, input_dim] -> [K, N]; ``mask`` ([N, H] or [K, N, H] bool, True on each
        segment's steps, which come first) limits each segment to its own steps."""

    # ------------------------------------------------------------------ common to every kind

    def fresh(self, generator: torch.Generator | None = None) -> "RewardModel":
        """A newly initialised model of the same kind and sizes (no normalisers, version 0)."""
        return type(self).from_spec(self.spec(), generator)

    def set_input_normaliser(self, inputs: Tensor | np.ndarray) -> None:
        """Set in_mean/in_std to the mean/std of ``inputs`` [N, input_dim]."""
        x = torch.as_tensor(inputs, dtype=torch.float32).reshape(-1, self.input_dim)
        self.in_mean.copy_(x.mean(0))
        self.in_std.copy_(x.std(0, unbiased=False).clamp_min(1e-6))

    def inputs(self, obs, act=None, lead: int = 1) -> Tensor:
        """Net inputs [*lead_shape, input_dim] from obs [*lead_shape, *obs_shape] and act
        [*lead_shape, *act_shape] (``lead`` leading dims are kept, the rest flattened).

        Raises ValueError naming the problem when a size does not match this model."""
        o = _tensor(obs)
        if o.dim() < lead:
            raise ValueError(f"obs has shape {list(o.shape)}: expected {lead} batch dim(s) then the observation")
        lead_shape, step_shape = o.shape[:lead], list(o.shape[lead:])
        if math.prod(step_shape) != self.obs_dim:
            raise ValueError(f"observation size {math.prod(step_shape)} (shape {step_shape}) "
                             f"does not match this reward model's obs_dim {self.obs_dim}")
        if self.state_only:
            return flat_inputs(o, None, True, lead)
        a = None if act is None else _tensor(act)
        if a is None or (a.numel() == 0 and o.numel() > 0):
            raise ValueError(f"this reward model is r̂(s,a): send actions [batch, {self.act_dim}] with the observations")
        if tuple(a.shape[:lead]) != tuple(lead_shape):
            raise ValueError(f"actions have batch shape {list(a.shape[:lead])} but observations "
                             f"{list(lead_shape)}: send one action per observation")
        if math.prod(a.shape[lead:]) != self.act_dim:
            raise ValueError(f"action size {math.prod(a.shape[lead:])} does not match this reward model's "
                             f"act_dim {self.act_dim}")
        return flat_inputs(o, a, False, lead)

    def to_snapshot(self) -> RewardModelSnapshot:
        return snapshot_of(self)

    @classmethod
    def from_snapshot(cls, msg: RewardModelSnapshot, device: torch.device | str | None = None) -> "RewardModel":
        """Rebuild a model of this kind from its snapshot (on ``device``, default the CPU); raises
        ValueError if the snapshot does not describe one."""
        spec = _spec(msg)
        if spec.get("kind") != cls.kind:
            raise ValueError(f"reward model snapshot v{msg.version} is of kind {spec.get('kind')!r}, "
                             f"this pbrl reads {cls.kind!r}")
        try:
            model = cls.from_spec(spec)
        except (KeyError, TypeError) as exc:
            raise ValueError(f"reward model snapshot v{msg.version}: spec {spec} lacks or garbles {exc}") from None
        _load(model, msg)
        return model if device is None else model.to(device)


# ---------------------------------------------------------------------- the registry

MODELS: dict[str, type[RewardModel]] = {}   # by reward_service.model; read through registered()
_imported = False


def registered() -> dict[str, type[RewardModel]]:
    """Every kind by name, pbrl.nets.REWARD_MODELS' modules imported on the first call (the kinds
    import this module, so it cannot import them at its own import)."""
    global _imported
    if not _imported:
        _imported = True
        for module in REWARD_MODELS.values():
            importlib.import_module(module)
    return MODELS


def register(name: str, kind: str):
    """Class decorator: register a :class:`RewardModel` subclass as reward_service.model ``name``,
    whose snapshots' spec has ``kind``. Either taken already is a ValueError."""
    def add(cls: type[RewardModel]) -> type[RewardModel]:
        for other in MODELS.values():
            if other.name == name or other.kind == kind:
                raise ValueError(f"reward model {name!r} (snapshot kind {kind!r}) clashes with "
                                 f"{other.__module__}.{other.__qualname__}, registered as {other.name!r} "
                                 f"(kind {other.kind!r})")
        cls.name, cls.kind = name, kind
        MODELS[name] = cls
        return cls
    return add


def build_reward_model(cfg, obs_dim: int, act_dim: int, segment_length: int,
                       generator: torch.Generator | None = None) -> RewardModel:
    """A freshly initialised model of the kind ``cfg.model`` names (a ``RewardServiceConfig``), for
    segments of up to ``segment_length`` steps."""
    models = registered()
    if cfg.model not in models:
        raise ValueError(f"reward_service.model {cfg.model!r} names no registered reward model kind "
                         f"(registered: {', '.join(sorted(models))}): import the module that registers it")
    return models[cfg.model].from_config(cfg, obs_dim, act_dim, segment_length, generator)


# ---------------------------------------------------------------------- snapshots

def snapshot_of(model: RewardModel) -> RewardModelSnapshot:
    """A model's snapshot: its spec, CPU tensors and bookkeeping (version, normaliser, labels,
    held-out accuracy)."""
    msg = RewardModelSnapshot(
        version=model.version, spec_json=json.dumps(model.spec(), sort_keys=True),
        norm_mean=model.norm_mean, norm_std=model.norm_std, num_labels=model.num_labels,
        heldout_accuracy=model.heldout_accuracy,
    )
    pack_named({k: v.detach().cpu().numpy() for k, v in model.state_dict().items()}, msg.tensors)
    return msg


def model_from_snapshot(msg: RewardModelSnapshot, device: torch.device | str | None = None) -> RewardModel:
    """Rebuild whichever registered kind a snapshot's spec names (on ``device``, default the CPU).
    Raises ValueError for a kind no imported module registered, or a snapshot that does not fit
    its spec."""
    kind = _spec(msg).get("kind")
    for cls in registered().values():
        if cls.kind == kind:
            return cls.from_snapshot(msg, device)
    raise ValueError(f"reward model snapshot v{msg.version} is of kind {kind!r}, this pbrl reads "
                     f"{' or '.join(sorted(repr(cls.kind) for cls in MODELS.values()))}")


def _spec(msg: RewardModelSnapshot) -> dict:
    try:
        spec = json.loads(msg.spec_json)
    except json.JSONDecodeError as exc:
        raise ValueError(f"reward model snapshot v{msg.version}: spec_json is not JSON ({exc})") from None
    if not isinstance(spec, dict):
        raise ValueError(f"reward model snapshot v{msg.version}: spec_json is not a mapping")
    return spec


def _load(model: RewardModel, msg: RewardModelSnapshot) -> None:
    """Load a snapshot's tensors and bookkeeping into ``model``, built from its spec; raises
    ValueError when they do not fit it."""
    tensors = unpack_named(msg.tensors, T.REWARD_MODEL)
    expected = model.state_dict()
    if set(tensors) != set(expected):
        raise ValueError(f"reward model snapshot v{msg.version}: tensors {sorted(tensors)} do not "
                         f"match the spec's {sorted(expected)}")
    for name, value in tensors.items():
        if tuple(value.shape) != tuple(expected[name].shape):
            raise ValueError(f"reward model snapshot v{msg.version}: {name} has shape "
                             f"{list(value.shape)}, the spec needs {list(expected[name].shape)}")
    model.load_state_dict({k: torch.from_numpy(np.array(v, np.float32)) for k, v in tensors.items()})
    if not (msg.norm_std > 0 and math.isfinite(msg.norm_std) and math.isfinite(msg.norm_mean)):
        raise ValueError(f"reward model snapshot v{msg.version}: normaliser "
                         f"({msg.norm_mean}, {msg.norm_std}) is not usable")
    model.version = int(msg.version)
    model.norm_mean = float(msg.norm_mean)
    model.norm_std = float(msg.norm_std)
    model.num_labels = int(msg.num_labels)
    model.heldout_accuracy = float(msg.heldout_accuracy)
