"""Reward-fit methods: what a method such as SURF or RIME adds to the Bradley-Terry fit
(reward_service.training.fit), one file each, registered by name.

A method is a :class:`FitMethod` subclass decorated with :func:`register`; it holds

- ``Config``, a dataclass of its settings, and ``check(settings, cfg)`` for what they must satisfy
  (with the service's other keys); ``wanted(settings, given)``: whether a fit runs it;
- ``Metrics``, a dataclass of what it reports, whose defaults are what a fit without it reports,
  and whose ``published()`` are the reward service's metrics of it;
- the hooks the fit calls, each a no-op unless overridden: :meth:`~FitMethod.before_fit` (once,
  before training: RIME's warm start), :meth:`~FitMethod.epoch_labels` (the labels and weights of
  each epoch: RIME's selection), :meth:`~FitMethod.minibatch_loss` (a term added to each
  minibatch's loss: SURF's pseudo-labels), :meth:`~FitMethod.keep_epoch` (early stopping kept this
  epoch's weights) and :meth:`~FitMethod.metrics`.

The files of this package are imported the first time the registry is read (:func:`registered`),
so a new method is one new file here; their ``Config`` fields are keys of the ``reward_service:``
section, flat (``surf``, ``surf_ratio``, ...: reward_service.config composes them into
RewardServiceConfig). A method registered from elsewhere later (an extension's) has its keys under
``reward_service.fit_methods.<name>``, and naming it there turns it on. ``given`` is what a caller
hands a method for one fit (``fit(..., given={name: ...})``): SURF's unlabelled segments, the warm
start's pooled steps.
"""

from __future__ import annotations

import importlib
import pkgutil
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Any, ClassVar

from pbrl.config import from_dict

if TYPE_CHECKING:
    import numpy as np
    import torch

    from pbrl.nets.reward_models import RewardModel
    from reward_service.config import RewardServiceConfig
    from reward_service.training import FitResult, PairData


@dataclass
class NoSettings:
    """The settings of a method that has none."""


@dataclass
class NoMetrics:
    """The metrics of a method that reports none."""

    def published(self) -> dict[str, float]:
        return {}


@dataclass
class TrainingLabels:
    """The labels one fit trains on: ``rows`` of ``data``, their pairs ``left``/``right`` [n, H, D]
    and labels ``y`` [n] on the fit's device."""

    data: PairData
    rows: np.ndarray
    left: torch.Tensor
    right: torch.Tensor
    y: torch.Tensor

    @property
    def device(self) -> torch.device:
        return self.left.device


@dataclass
class Minibatch:
    """One minibatch as the fit trains on it: ``idx`` [K, b] (row k: member k's pairs, indices
    into the TrainingLabels), the pairs ``left``/``right`` [K, b, H', D] (cropped where cropping is
    on, ``mask`` [K, b, H'] then marking each crop's steps), and the BT ``logits`` [K, b]."""

    idx: torch.Tensor
    left: torch.Tensor
    right: torch.Tensor
    mask: torch.Tensor | None
    logits: torch.Tensor


class FitMethod:
    """What one method adds to a fit; an instance lives for one fit (see the module docstring)."""

    name: ClassVar[str] = ""           # set by register
    Config: ClassVar[type] = NoSettings
    Metrics: ClassVar[type] = NoMetrics

    def __init__(self, settings: Any, cfg: RewardServiceConfig, labels: TrainingLabels, given: Any,
                 rng: np.random.Generator):
        self.settings, self.cfg, self.labels, self.given = settings, cfg, labels, given

    @classmethod
    def check(cls, settings: Any, cfg: RewardServiceConfig) -> None:
        """Raise pbrl.config.ConfigError, naming the key, where the settings cannot work."""

    @classmethod
    def wanted(cls, settings: Any, given: Any) -> bool:
        """Whether a fit with these settings and ``given`` runs the method."""
        return True

    def before_fit(self, model: RewardModel, rng: np.random.Generator) -> RewardModel | None:
        """Once, before training: a model to fine-tune instead of ``model`` (whatever ``retrain``
        says), or None to leave the fit as it is."""
        return None

    def epoch_labels(self, net: RewardModel, epoch: int, target: torch.Tensor,
                     weight: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """At the start of each epoch (from 1): the labels [n] the epoch trains on and their
        weights [n] (None: all 1), from those given (the TrainingLabels' y and None, or an earlier
        method's)."""
        return target, weight

    def minibatch_loss(self, net: RewardModel, batch: Minibatch) -> torch.Tensor | None:
        """A term added to the minibatch's loss (summed over members, as the BT term is), or None."""
        return None

    def keep_epoch(self) -> None:
        """The weights after the epoch just trained are the fit's (so far): the last epoch's, or
        early stopping's best."""

    def metrics(self) -> Any:
        """What the method reports of the fit: a ``Metrics``."""
        return self.Metrics()


_REGISTRY: dict[str, type[FitMethod]] = {}
_discovered = False


def register(name: str):
    """Class decorator: register a FitMethod subclass under ``name``."""

    def add(cls: type[FitMethod]) -> type[FitMethod]:
        if name in _REGISTRY and _REGISTRY[name] is not cls:
            raise ValueError(f"fit method {name!r} is registered twice: {_REGISTRY[name].__module__} "
                             f"and {cls.__module__}")
        cls.name = name
        _REGISTRY[name] = cls
        return cls

    return add


def registered() -> dict[str, type[FitMethod]]:
    """Every registered method by name, this package's files imported first."""
    global _discovered
    if not _discovered:
        _discovered = True
        for module in pkgutil.iter_modules(__path__):
            importlib.import_module(f"{__name__}.{module.name}")
    return _REGISTRY


def in_package(cls: type[FitMethod]) -> bool:
    """Whether a method is one of this package's, whose settings are keys of the reward_service
    section itself, rather than an extension's (a ``fit_methods`` section)."""
    return cls.__module__.startswith(__name__ + ".")


def settings_of(cls: type[FitMethod], cfg: RewardServiceConfig) -> Any | None:
    """A method's settings from ``cfg``; None for an extension's method ``fit_methods`` does not name."""
    if in_package(cls):
        return cls.Config(**{f.name: getattr(cfg, f.name) for f in fields(cls.Config)})
    if cls.name not in cfg.fit_methods:
        return None
    return from_dict(cls.Config, cfg.fit_methods[cls.name], f"reward_service.fit_methods.{cls.name}")


def build(cfg: RewardServiceConfig, labels: TrainingLabels, given: dict[str, Any],
          rng: np.random.Generator) -> list[FitMethod]:
    """The methods one fit runs, in registration order."""
    out = []
    for name, cls in registered().items():
        settings = settings_of(cls, cfg)
        if settings is not None and cls.wanted(settings, given.get(name)):
            out.append(cls(settings, cfg, labels, given.get(name), rng))
    return out


def published(result: FitResult | None) -> dict[str, float]:
    """Every registered method's reward-service metrics of ``result`` (their defaults where the
    method did not run, or without a fit)."""
    out: dict[str, float] = {}
    for name, cls in registered().items():
        got = result.method_metrics.get(name) if result is not None else None
        out.update((got if got is not None else cls.Metrics()).published())
    return out


def package_settings() -> tuple[type, ...]:
    """The settings dataclasses of this package's methods, whose fields are keys of the
    ``reward_service:`` section (RewardServiceConfig derives from them); refused where two
    methods claim one key."""
    owner: dict[str, str] = {}
    out = []
    for name, cls in registered().items():
        if not in_package(cls):
            continue
        for f in fields(cls.Config):
            if f.name in owner:
                raise ValueError(f"fit methods {owner[f.name]!r} and {name!r} both declare the key {f.name!r}")
            owner[f.name] = name
        if fields(cls.Config):
            out.append(cls.Config)
    return tuple(out)
