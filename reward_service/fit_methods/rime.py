"""RIME (Cheng et al. 2024): robust label selection (``rime``) and its warm start
(``rime_warm_start_steps``).

The selection: at the start of each epoch every training label's KL(ỹ ‖ P̄) against the
ensemble-mean prediction P̄ (plain BT) is computed; labels under
τ_lower = −ln ρ + α ρ + min(β_t s_KL, 3) are trusted, labels over τ_upper (not ties) are trained
flipped, the rest sit the epoch out. As in the paper's code: ρ, the bound on the clean loss, is an
exponential average (rate 0.1, from 0) of the largest trusted KL of the epochs before, so the first
epoch trusts everything, and nothing is flipped in the first tenth of the epochs (before the net
has seen the labels, its confidence says nothing about them); s_KL is the variance of the previous
epoch's trusted KL values (the std of all of them, the paper's wording, left τ_lower too loose to
drop most wrong labels: see tests/test_reward_methods.py); β_t falls linearly from
``rime_beta_max`` at the first epoch to ``rime_beta_min`` at the last epoch of the fit (the paper's
code decays it over its first 60 reward-update epochs of a run; the service refits from scratch, so
each fit is one such run). With early stopping the kept epoch's selection is reported.

The warm start (:func:`warm_start`) regresses the ensemble on the normalised k-NN state-entropy
reward of pooled steps (pbrl.nets.state_entropy, the learner's PEBBLE reward) when the first
preference fit is due (the caller hands it :class:`WarmStartData` then); that fit fine-tunes the
warm-started net whatever ``retrain`` says. Later fits follow ``retrain``: with "finetune" the whole
chain descends from the warm start, with "scratch" (the default) only the first fit does, which is
the move from pre-training to preference training the warm start is for. It needs a per-step
reward, which the Preference Transformer (``model: transformer``) does not have.

torch and the fit's functions are imported where the hooks run: reward_service.config reads this
file's settings, and the config side (deploy/) starts without torch.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from pbrl import devices
from pbrl.config import ConfigError
from reward_service.fit_methods import FitMethod, register

if TYPE_CHECKING:
    import torch

    from pbrl.nets.reward import RewardEnsemble
    from pbrl.nets.reward_models import RewardModel

# a label's status per row of PairData (RimeMetrics.status)
NOT_TRAINED, TRUSTED, FLIPPED, DROPPED = -1, 0, 1, 2


@dataclass
class RimeConfig:
    rime: bool = False                 # RIME's denoising: train each epoch on trusted and flipped labels
    rime_alpha: float = 0.5            # trust KL(ỹ‖P̂) < −ln ρ + α·ρ + min(β_t·s_KL, 3) (α ∈ (0, 0.5];
                                       # ρ and s_KL as the paper's code has them: the module docstring)
    rime_beta_max: float = 3.0         # β_t, linear over a fit's epochs from beta_max to beta_min
    rime_beta_min: float = 1.0
    rime_tau_upper: float = 6.907755278982137  # flip a label whose KL(ỹ‖P̂) exceeds it (3 ln 10, the code's)


@dataclass
class RimeMetrics:
    """The kept epoch's selection: counts, the audit of its flips, and each row's status."""

    trusted: int = 0
    flipped: int = 0
    dropped: int = 0
    flips_right: float = math.nan      # the audit: flipped labels that now agree with the env returns
    status: np.ndarray | None = None   # [N] per row of the data: NOT_TRAINED/TRUSTED/FLIPPED/DROPPED

    def published(self) -> dict[str, float]:
        return {"rime_trusted": self.trusted, "rime_flipped": self.flipped, "rime_dropped": self.dropped,
                "rime_flips_right": self.flips_right}


def label_kl(y: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """KL(ỹ ‖ p) between Bernoulli labels ỹ = y (0, 1 or ½) and predictions p, elementwise."""
    import torch

    p = p.clamp(1e-7, 1 - 1e-7)

    def term(a, b):  # a ln(a / b), with 0 ln 0 = 0
        return torch.where(a > 0, a * torch.log(a.clamp_min(1e-12) / b), torch.zeros_like(a))

    return term(y, p) + term(1 - y, 1 - p)


@register("rime")
class Rime(FitMethod):
    """RIME's selection of one fit's training labels, epoch by epoch."""

    Config = RimeConfig
    Metrics = RimeMetrics
    RATE = 0.1          # the paper's code: RunningMeanStd(mode="fixed", lr=0.1) of the trusted KL's max
    MAX_SPREAD = 3.0    # the paper's code: β_t·s_KL is capped at 3

    def __init__(self, settings: RimeConfig, cfg, labels, given, rng):
        super().__init__(settings, cfg, labels, given, rng)
        self.rho = 0.0          # the running bound on the clean (trusted) KL: from 0, so epoch 1 trusts all
        self.spread = 0.0       # s_KL: the variance of the previous epoch's trusted KL values
        self.lower = math.inf
        self.status = self.kept = None

    @classmethod
    def check(cls, settings: RimeConfig, cfg) -> None:
        if settings.rime_alpha <= 0 or settings.rime_tau_upper <= 0:
            raise ConfigError(f"reward_service.rime_alpha and rime_tau_upper must be > 0, not "
                              f"{settings.rime_alpha} and {settings.rime_tau_upper}")
        if not 0 <= settings.rime_beta_min <= settings.rime_beta_max:
            raise ConfigError(f"reward_service.rime_beta_min and rime_beta_max must satisfy 0 <= min <= max, "
                              f"not {settings.rime_beta_min} and {settings.rime_beta_max}")

    @classmethod
    def wanted(cls, settings: RimeConfig, given) -> bool:
        return settings.rime

    def beta(self, epoch: int) -> float:
        s, epochs = self.settings, self.cfg.epochs
        if epochs <= 1:
            return s.rime_beta_max
        return s.rime_beta_max - (s.rime_beta_max - s.rime_beta_min) * (epoch - 1) / (epochs - 1)

    def select(self, net: RewardModel, epoch: int) -> np.ndarray:
        """TRUSTED / FLIPPED / DROPPED [n] of the training labels under ``net``."""
        import torch

        from reward_service.training import ensemble_logits

        s, labels, y = self.settings, self.labels, self.labels.y
        kl = label_kl(y, torch.sigmoid(ensemble_logits(net, labels.left, labels.right)).mean(0))
        self.lower = (-math.log(max(self.rho, 1e-8)) + s.rime_alpha * self.rho
                      + min(self.beta(epoch) * self.spread, self.MAX_SPREAD))
        # the first tenth of the epochs trains on every label as given: before the net has seen the
        # labels its confidence says nothing about them (a warm-started net is confident about the
        # state-entropy reward, and flipping by it inverted the learned reward)
        warming = epoch <= max(1, self.cfg.epochs // 10)
        flip = (kl > s.rime_tau_upper) & (y != 0.5) & (not warming)
        trust = (kl < self.lower) & ~flip
        status = np.full(len(y), DROPPED, np.int8)
        status[trust.cpu().numpy()] = TRUSTED
        status[flip.cpu().numpy()] = FLIPPED
        if trust.any():
            trusted = kl[trust]
            self.rho += (trusted.max().item() - self.rho) * self.RATE
            self.spread = trusted.var(unbiased=False).item()
        return status

    def epoch_labels(self, net, epoch, target, weight):
        import torch

        self.status = self.select(net, epoch)
        code = torch.from_numpy(self.status).to(self.labels.device)
        return torch.where(code == FLIPPED, 1 - target, target), (code != DROPPED).to(torch.float32)

    def keep_epoch(self) -> None:
        self.kept = self.status

    def metrics(self) -> RimeMetrics:
        """The kept epoch's counts, and the audit of its flips (env returns)."""
        data, train, status = self.labels.data, self.labels.rows, self.kept
        out = RimeMetrics(status=np.full(len(data), NOT_TRAINED, np.int8))
        out.status[train] = status
        out.trusted = int((status == TRUSTED).sum())
        out.flipped = int((status == FLIPPED).sum())
        out.dropped = int((status == DROPPED).sum())
        if data.env_return is not None:
            flipped = train[status == FLIPPED]
            ret = np.asarray(data.env_return, np.float64)[flipped]
            now = 1.0 - data.y[flipped]                 # the label trained on
            out.flips_right = float(((ret[:, 0] > ret[:, 1]) == (now > 0.5))[ret[:, 0] != ret[:, 1]].sum())
        return out


# ---------------------------------------------------------------- the warm start

WARM_START_BATCH = 1024   # steps per gradient step of the warm start (RIME's SAC batch on DMC)


@dataclass
class WarmStartConfig:
    rime_warm_start_steps: int = 0     # RIME's warm start: gradient steps regressing r̂ on the pool's
                                       # k-NN state-entropy reward before the first fit, which then
                                       # fine-tunes it (later fits follow retrain); 0: off
    rime_warm_start_k: int = 5         # the k of the warm start's k-th nearest neighbour


@dataclass
class WarmStart:
    """The warm start: gradient steps, final mean squared error, and the Pearson correlation of
    the ensemble-mean prediction with the normalised intrinsic reward on the steps it regressed
    (0 steps, nan: no warm start)."""

    steps: int = 0
    loss: float = math.nan
    correlation: float = math.nan

    def published(self) -> dict[str, float]:
        return {"rime_warm_start_correlation": self.correlation}


@dataclass
class WarmStartData:
    """What a warm start regresses on: net inputs [S, D] of pooled steps, their states [S, obs_dim]
    and reference states [R, obs_dim] (other pooled steps) for the k-NN distances."""

    inputs: np.ndarray
    states: np.ndarray
    refs: np.ndarray


def intrinsic_reward(states: np.ndarray, refs: np.ndarray, k: int) -> np.ndarray:
    """The normalised state-entropy reward of ``states`` [S, obs_dim] among ``refs`` [R, obs_dim]:
    PEBBLE's r_int = log(1 + ‖s − s_k‖) divided by its std (pbrl.nets.state_entropy, the learner's), less
    its mean over ``states``."""
    import torch

    from pbrl.nets.state_entropy import StateEntropyReward

    r = StateEntropyReward(k)(torch.as_tensor(states, dtype=torch.float32).reshape(len(states), -1),
                              torch.as_tensor(refs, dtype=torch.float32).reshape(len(refs), -1))
    return (r - r.mean()).numpy()


def warm_start(model: RewardEnsemble, data: WarmStartData, cfg, rng: np.random.Generator
               ) -> tuple[RewardEnsemble, WarmStart]:
    """A copy of ``model``, its input normaliser set from ``data.inputs``, each member's raw r̂
    regressed (mean squared error, Adam at ``cfg.lr``) on :func:`intrinsic_reward` for
    ``cfg.rime_warm_start_steps`` steps of WARM_START_BATCH random steps (a draw per member)."""
    import torch

    from reward_service.training import agreement

    target = intrinsic_reward(data.states, data.refs, cfg.rime_warm_start_k).astype(np.float32)
    device = devices.resolve(cfg.device, "reward_service.device")
    x = torch.from_numpy(np.ascontiguousarray(data.inputs, np.float32)).to(device)
    t = torch.from_numpy(target).to(device)
    net = copy.deepcopy(model).to(device)
    net.set_input_normaliser(x)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    size = min(WARM_START_BATCH, len(x))
    for _ in range(cfg.rime_warm_start_steps):
        idx = torch.from_numpy(rng.integers(0, len(x), (net.members, size))).to(device)
        loss = ((net.raw(x[idx]) - t[idx]) ** 2).mean(1).sum()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    with torch.no_grad():
        predicted = net.raw(x)
    mse = ((predicted - t) ** 2).mean().item()
    return net, WarmStart(cfg.rime_warm_start_steps, mse, agreement(predicted.mean(0).cpu().numpy(), target))


@register("rime_warm_start")
class RimeWarmStart(FitMethod):
    """The warm start before the fit it is handed WarmStartData for."""

    Config = WarmStartConfig
    Metrics = WarmStart

    @classmethod
    def check(cls, settings: WarmStartConfig, cfg) -> None:
        if settings.rime_warm_start_steps < 0:
            raise ConfigError(f"reward_service.rime_warm_start_steps must be >= 0, not "
                              f"{settings.rime_warm_start_steps}")
        if not 1 <= settings.rime_warm_start_k < cfg.norm_samples:
            raise ConfigError(f"reward_service.rime_warm_start_k must be in [1, norm_samples="
                              f"{cfg.norm_samples}), not {settings.rime_warm_start_k}")
        if cfg.model == "transformer" and settings.rime_warm_start_steps:
            raise ConfigError("reward_service.rime_warm_start_steps regresses a per-step reward on single "
                              "steps, which a Preference Transformer (model=transformer) does not have: "
                              "set rime_warm_start_steps=0 or model=mlp")

    @classmethod
    def wanted(cls, settings: WarmStartConfig, given: WarmStartData | None) -> bool:
        return given is not None

    def before_fit(self, model, rng):
        model, self.record = warm_start(model, self.given, self.cfg, rng)
        return model

    def metrics(self) -> WarmStart:
        return self.record
