"""SURF (Park et al. 2022; ``surf``): pseudo-labels of confident unlabelled pairs.

With each minibatch of b labelled pairs, ``surf_ratio``·b fresh pairs of unlabelled pool segments
are drawn; a pair whose ensemble-mean prediction p̄ (plain BT, no error model) is confident,
max(p̄, 1 − p̄) > ``surf_tau``, gets the hard pseudo-label [p̄ > ½] and adds ``surf_weight`` × its
BT loss (on crops of it when cropping is on; the label comes from the full segments), averaged over
all the drawn pairs as SURF's 1/(μB) does. The env reward of the pseudo-labelled segments is an
audit only (SurfMetrics.pseudo_label_agreement), never a signal. Its draws come from a stream of
its own, so that the labelled minibatches and crops are drawn as without SURF.

torch and the fit's functions are imported where the hooks run: reward_service.config reads this
file's settings, and the config side (deploy/) starts without torch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from typing import TYPE_CHECKING

import numpy as np

from pbrl.config import ConfigError
from reward_service.fit_methods import FitMethod, Minibatch, register

if TYPE_CHECKING:
    import torch

    from pbrl.nets.reward_models import RewardModel


@dataclass
class SurfConfig:
    surf: bool = False                 # SURF's pseudo-labels of unlabelled pool pairs
    surf_ratio: int = 4                # unlabelled pairs drawn per labelled pair of a minibatch (SURF's
                                       # μ = 4); 0: off
    surf_tau: float = 0.99             # pseudo-label a pair when max(p̄, 1 − p̄) > surf_tau
    surf_weight: float = 1.0           # λ, the weight of the pseudo-labels' loss
    surf_segments: int = 2000          # pool segments handed to a fit for SURF (memory bound)


@dataclass
class SurfMetrics:
    pseudo_labels: int = 0             # pseudo-labelled pairs trained on, over all epochs
    pseudo_pairs: int = 0              # unlabelled pairs drawn, over all epochs
    pseudo_label_agreement: float = math.nan  # the audit: share of the pseudo-labels that the env
                                       # returns agree with (pairs of unequal env return)

    def published(self) -> dict[str, float]:
        return {"surf_pseudo_labels": self.pseudo_labels, "surf_unlabelled_pairs": self.pseudo_pairs,
                "surf_pseudo_label_env_agreement": self.pseudo_label_agreement}


@dataclass
class UnlabelledSegments:
    """What a fit hands SURF: net inputs [U, H, D] of pool segments, and their env returns [U]
    (the pseudo-labels' audit only; None: no audit)."""

    inputs: np.ndarray
    returns: np.ndarray | None = None


def pseudo_labels(model: RewardModel, left: torch.Tensor, right: torch.Tensor,
                  tau: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """SURF's pseudo-labels of unlabelled pairs left/right [m, H, D]: (y [m], 1.0 where the
    ensemble-mean p̄ = mean_k sigmoid(R_k(left) - R_k(right)) is over ½, else 0.0; the confidence
    max(p̄, 1 - p̄) [m]; used [m] bool, confidence > tau)."""
    import torch

    from reward_service.training import ensemble_logits

    p = torch.sigmoid(ensemble_logits(model, left, right)).mean(0)
    confidence = torch.maximum(p, 1 - p)
    return (p > 0.5).to(torch.float32), confidence, confidence > tau


@register("surf")
class Surf(FitMethod):
    """SURF's pseudo-labelled pairs of unlabelled segments, drawn afresh with every minibatch."""

    Config = SurfConfig
    Metrics = SurfMetrics

    def __init__(self, settings: SurfConfig, cfg, labels, given: UnlabelledSegments, rng):
        import torch

        super().__init__(settings, cfg, labels, given, rng)
        self.x = torch.from_numpy(np.ascontiguousarray(given.inputs, np.float32)).to(labels.device)
        self.returns = None if given.returns is None else np.asarray(given.returns, np.float64)
        self.rng = rng.spawn(1)[0]
        self.drawn = self.used = self.audited = self.agreed = 0

    @classmethod
    def check(cls, settings: SurfConfig, cfg) -> None:
        if settings.surf_ratio < 0:
            raise ConfigError(f"reward_service.surf_ratio must be >= 0, not {settings.surf_ratio}")
        if settings.surf_segments < 2:
            raise ConfigError(f"reward_service.surf_segments must be at least 2, not {settings.surf_segments}")
        if not 0.5 <= settings.surf_tau < 1.0:
            raise ConfigError(f"reward_service.surf_tau must be in [0.5, 1), not {settings.surf_tau}")
        if settings.surf_weight < 0:
            raise ConfigError(f"reward_service.surf_weight must be >= 0, not {settings.surf_weight}")

    @classmethod
    def wanted(cls, settings: SurfConfig, given: UnlabelledSegments | None) -> bool:
        return bool(settings.surf and settings.surf_ratio and given is not None and len(given.inputs) >= 2)

    def minibatch_loss(self, net: RewardModel, batch: Minibatch) -> torch.Tensor | None:
        """surf_weight × the BT loss of surf_ratio·b fresh pairs' confident pseudo-labels (summed
        over members, averaged over every drawn pair); None when none is confident."""
        import torch

        from reward_service.training import crop_pairs, draw_crops, preference_logits, preference_loss

        s, cfg, n = self.settings, self.cfg, len(self.x)
        m = s.surf_ratio * batch.idx.shape[1]
        a = self.rng.integers(0, n, m)
        b = (a + self.rng.integers(1, n, m)) % n           # two distinct segments
        on = self.x.device
        left, right = self.x[torch.from_numpy(a).to(on)], self.x[torch.from_numpy(b).to(on)]
        y, _, used = pseudo_labels(net, left, right, s.surf_tau)
        self.drawn += m
        k = int(used.sum())
        if not k:
            return None
        self.used += k
        keep = used.cpu().numpy()
        if self.returns is not None:                         # the audit: never a training signal
            ra, rb = self.returns[a[keep]], self.returns[b[keep]]
            decided = ra != rb
            self.audited += int(decided.sum())
            self.agreed += int(((y.cpu().numpy()[keep] > 0.5) == (ra > rb))[decided].sum())
        left, right, y = left[used], right[used], y[used]
        if cfg.crop_max:
            crops = draw_crops(k, left.shape[1], cfg.crop_min, cfg.crop_max, self.rng)
            logits = preference_logits(net, *crop_pairs(left, right, *crops))
        else:
            logits = preference_logits(net, left, right)
        per = preference_loss(logits, y.expand_as(logits), cfg.error_model_rate)
        return s.surf_weight * (per.sum(1) / m).sum()

    def metrics(self) -> SurfMetrics:
        return SurfMetrics(self.used, self.drawn, self.agreed / self.audited if self.audited else math.nan)
