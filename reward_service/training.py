"""Fitting the ensemble to preference labels (Bradley-Terry cross-entropy).

    P̂_k[σ⁰ ≻ σ¹] = sigmoid(R_k(σ⁰) - R_k(σ¹)),  R_k(σ) = Σ_t r̂_k(s_t, a_t)

optionally under the random-answer error model P = (1 - ε) P̂ + ε/2. Labels y are P[σ⁰ ≻ σ¹]:
1, 0 or 0.5 for a tie. With ``model: transformer`` (offline refits) R_k is member k's Preference
Transformer score S(σ) (pbrl.nets.preference_transformer); all below applies to it but RIME's warm
start. Each member trains on its own bootstrap resample of the training labels (or all of them) in
its own minibatch order; held-out labels are never trained on, and never choose
anything: with early stopping a fixed share of the *training* labels (``early_stopping_fraction``,
chosen by query id) picks the epoch instead of being trained on, and the held-out accuracy reported
is of the untouched held-out set.

With temporal cropping (SURF, QPA; ``crop_min``/``crop_max``) each training pair of a minibatch is
replaced by random sub-segments of one drawn length H' ∈ [crop_min, crop_max], cut at independent
offsets from σ⁰ and σ¹, with the pair's label; R_k of a crop is the sum over its H' steps.
Held-out (and train) accuracy is always measured on the full segments.

SURF (Park et al. 2022; ``surf``): with each minibatch of b labelled pairs, ``surf_ratio``·b fresh
pairs of unlabelled pool segments are drawn; a pair whose ensemble-mean prediction p̄ (plain BT, no
error model) is confident, max(p̄, 1 − p̄) > ``surf_tau``, gets the hard pseudo-label [p̄ > ½] and
adds ``surf_weight`` × its BT loss (on crops of it when cropping is on; the label comes from the
full segments), averaged over all the drawn pairs as SURF's 1/(μB) does. The env reward of the
pseudo-labelled segments is an audit only (FitResult.pseudo_label_agreement), never a signal.

RIME (Cheng et al. 2024; ``rime``): at the start of each epoch every training label's
KL(ỹ ‖ P̄) against the ensemble-mean prediction P̄ (plain BT) is computed; labels under
τ_lower = −ln ρ + α ρ + min(β_t s_KL, 3) are trusted, labels over τ_upper (not ties) are trained
flipped, the rest sit the epoch out. As in the paper's code: ρ, the bound on the clean loss, is an
exponential average (rate 0.1, from 0) of the largest trusted KL of the epochs before, so the first
epoch trusts everything, and nothing is flipped in the first tenth of the epochs (before the net
has seen the labels, its confidence says nothing about them); s_KL is the variance of the previous epoch's trusted KL values (the std of
all of them, the paper's wording, left τ_lower too loose to drop most wrong labels: see
tests/test_reward_methods.py); β_t falls linearly from ``rime_beta_max`` at the first epoch to
``rime_beta_min`` at the last epoch of the fit (the paper's code decays it over its first 60
reward-update epochs of a run; the service refits from scratch, so each fit is one such run).
RIME's warm start (:func:`warm_start`, ``rime_warm_start_steps``) regresses the ensemble on the
normalised k-NN state-entropy reward of pooled steps (pbrl.nets.state_entropy, the learner's PEBBLE
reward) when the first preference fit is due; that fit fine-tunes the warm-started net whatever
``retrain`` says. Later fits follow ``retrain``: with "finetune" the whole chain descends from the
warm start, with "scratch" (the default) only the first fit does, which is the move from
pre-training to preference training the warm start is for.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import queue
import threading
import time
import zlib
from dataclasses import dataclass

import numpy as np
import torch

from pbrl import devices
from pbrl.nets.preference_transformer import PreferenceTransformerEnsemble
from pbrl.nets.reward import RewardEnsemble, flat_inputs
from pbrl.bus.schema import PreferenceQuery, unpack
from pbrl.nets.state_entropy import StateEntropyReward
from reward_service.config import RewardServiceConfig


RewardModel = RewardEnsemble | PreferenceTransformerEnsemble   # what fit() trains (cfg.model)


def build_reward_model(cfg: RewardServiceConfig, obs_dim: int, act_dim: int, segment_length: int,
                       generator: torch.Generator | None = None) -> RewardModel:
    """A freshly initialised model as ``cfg.model`` names it: the MLP ensemble (ensemble_size
    members of hidden_sizes) or the Preference Transformer ensemble (ensemble_size members of the
    transformer_* sizes, for segments of up to ``segment_length`` steps)."""
    if cfg.model == "transformer":
        return PreferenceTransformerEnsemble(obs_dim, act_dim, cfg.ensemble_size, cfg.transformer_embed_dim,
                                             cfg.transformer_layers, cfg.transformer_heads, segment_length,
                                             cfg.state_only, generator=generator)
    return RewardEnsemble(obs_dim, act_dim, cfg.ensemble_size, cfg.hidden_sizes, cfg.state_only,
                          generator=generator)


@dataclass
class PairData:
    """Labelled pairs as net inputs: left/right [N, H, input_dim] float32, y [N] = P[left ≻ right],
    heldout [N] bool; optionally ids [N] (query ids: they fix the early-stopping split; without them
    a pair's contents do) and env_return [N, 2] (the env returns of left and right: audits only)."""

    left: np.ndarray
    right: np.ndarray
    y: np.ndarray
    heldout: np.ndarray
    ids: np.ndarray | None = None
    env_return: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.y)


def segment_inputs(obs: np.ndarray, act: np.ndarray, state_only: bool) -> np.ndarray:
    """Net inputs [n, H, D] float32 of segments: obs [n, H, *obs_shape], act [n, H, *act_shape]."""
    return flat_inputs(obs, act, state_only, lead=2).numpy()


def is_heldout(query_id: str, fraction: float) -> bool:
    """Whether a label is held out: fixed by its query id, so a restart keeps the same split."""
    return zlib.crc32(query_id.encode()) % 10_000 < fraction * 10_000


def early_stopping_split(data: PairData, rows: np.ndarray, fraction: float) -> np.ndarray:
    """Which of the training ``rows`` of ``data`` choose the early-stopping epoch (bool [len(rows)]).

    Fixed by query id like :func:`is_heldout`, with a hash of its own (so it does not pick the
    held-out labels again): a label is chosen when crc32(id + "#early-stopping") falls in the
    ``fraction``; without ids the pair's contents are hashed. Of two or more rows at least one is
    chosen and at least one is left to train on; ``fraction`` 0 (or fewer than 2 rows) chooses none."""
    chosen = np.zeros(len(rows), bool)
    if fraction <= 0 or len(rows) < 2:
        return chosen
    if data.ids is not None:
        keys = [(str(data.ids[i]) + "#early-stopping").encode() for i in rows]
    else:
        keys = [data.left[i].tobytes() + data.right[i].tobytes() for i in rows]
    h = np.array([zlib.crc32(k) % 10_000 for k in keys])
    chosen = h < fraction * 10_000
    if not chosen.any():
        chosen[np.argmin(h)] = True
    if chosen.all():
        chosen[np.argmax(h)] = False
    return chosen


class LabelSet:
    """Trainable labels as net inputs, in arrival order."""

    def __init__(self, state_only: bool, heldout_fraction: float):
        self.state_only = state_only
        self.heldout_fraction = heldout_fraction
        self._left: list[np.ndarray] = []
        self._right: list[np.ndarray] = []
        self._rewards: list[np.ndarray] = []
        self._y: list[float] = []
        self._heldout: list[bool] = []
        self._ids: list[str] = []

    def __len__(self) -> int:
        return len(self._y)

    def add(self, query: PreferenceQuery, y: float) -> None:
        for seg, out in ((query.left, self._left), (query.right, self._right)):
            obs, act = unpack(seg.obs, "obs")[None], unpack(seg.action, "action")[None]
            out.append(segment_inputs(obs, act, self.state_only)[0])
            self._rewards.append(unpack(seg.env_reward, "env_reward"))
        self._y.append(y)
        self._heldout.append(is_heldout(query.query_id, self.heldout_fraction))
        self._ids.append(query.query_id)

    def pair_data(self, max_labels: int = 0) -> PairData:
        """The most recent ``max_labels`` labels (all with 0); at least one is kept for training."""
        lo = max(0, len(self) - max_labels) if max_labels else 0
        heldout = np.asarray(self._heldout[lo:], bool)
        if heldout.all():
            heldout[:] = False
        returns = np.array([float(np.sum(r)) for r in self._rewards[2 * lo:]], np.float64).reshape(-1, 2)
        return PairData(np.stack(self._left[lo:]), np.stack(self._right[lo:]),
                        np.asarray(self._y[lo:], np.float32), heldout,
                        ids=np.asarray(self._ids[lo:], object), env_return=returns)

    def steps(self) -> tuple[np.ndarray, np.ndarray]:
        """Every labelled step: inputs [S, D] and env reward [S] (recent data before the pool fills)."""
        inputs = np.concatenate([np.stack(self._left), np.stack(self._right)])
        rewards = np.stack(self._rewards).reshape(len(self), 2, -1)
        return inputs.reshape(-1, inputs.shape[-1]), np.concatenate([rewards[:, 0], rewards[:, 1]]).reshape(-1)


# RIME's label status per row of PairData (FitResult.rime_status)
NOT_TRAINED, TRUSTED, FLIPPED, DROPPED = -1, 0, 1, 2


@dataclass
class WarmStart:
    """RIME's warm start: gradient steps, final mean squared error, and the Pearson correlation of
    the ensemble-mean prediction with the normalised intrinsic reward on the steps it regressed."""

    steps: int
    loss: float
    correlation: float


@dataclass
class FitResult:
    model: RewardModel
    epochs: int
    train_loss: float
    train_accuracy: float
    heldout_accuracy: float   # nan without held-out (non-tie) labels
    heldout_loss: float
    seconds: float
    best_epoch: int = 0                   # the epoch whose weights were kept (early stopping), else the last
    early_stopping_labels: int = 0        # training labels that chose the epoch instead of training
    pseudo_labels: int = 0                # SURF: pseudo-labelled pairs trained on, over all epochs
    pseudo_pairs: int = 0                 # SURF: unlabelled pairs drawn, over all epochs
    pseudo_label_agreement: float = math.nan  # SURF audit: share of the pseudo-labels that the env
                                          # returns agree with (pairs of unequal env return)
    rime_trusted: int = 0                 # RIME: labels of the kept epoch's selection ...
    rime_flipped: int = 0
    rime_dropped: int = 0
    rime_flips_right: float = math.nan    # RIME audit: flipped labels that now agree with the env returns
    rime_status: np.ndarray | None = None  # RIME: [N] per row of the data: NOT_TRAINED/TRUSTED/FLIPPED/DROPPED
    warm_start: WarmStart | None = None


def draw_crops(n: int, horizon: int, crop_min: int, crop_max: int,
               rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Random crops of ``n`` pairs of ``horizon``-step segments: (lengths, left_starts, right_starts),
    each [n] int64. A pair's length H' is uniform in [crop_min, crop_max] (clipped to ``horizon``);
    its two start offsets are drawn independently, each uniform in [0, horizon - H']."""
    hi = min(crop_max, horizon)
    lo = min(max(crop_min, 1), hi)
    lengths = rng.integers(lo, hi + 1, n)
    room = horizon - lengths + 1                 # start offsets 0 .. horizon - H'
    return lengths, rng.integers(0, room), rng.integers(0, room)


def crop_pairs(left, right, lengths: np.ndarray, left_starts: np.ndarray, right_starts: np.ndarray):
    """Cut pair i to left[i, left_starts[i]:+lengths[i]] and right[i, right_starts[i]:+lengths[i]].

    left/right: [N, H, D] numpy arrays or torch tensors. Returns (left_c, right_c, mask): the crops
    [N, L, D] (L = the longest crop; steps past a crop's own length are zeros) and mask [N, L] bool,
    True on a crop's steps, of the same kind as the inputs (and on their device)."""
    lengths = np.asarray(lengths, np.int64)
    n, horizon = left.shape[0], left.shape[1]
    width = int(lengths.max()) if n else 0
    steps = np.arange(width)
    mask = steps[None, :] < lengths[:, None]                                          # [N, L]
    rows = np.arange(n)[:, None]
    out = []
    for x, starts in ((left, left_starts), (right, right_starts)):
        at = np.minimum(np.asarray(starts, np.int64)[:, None] + steps[None, :], horizon - 1)
        if isinstance(x, torch.Tensor):
            on = x.device
            out.append(x[torch.from_numpy(rows).to(on), torch.from_numpy(at).to(on)]
                       * torch.from_numpy(mask).to(on)[..., None].to(x.dtype))
        else:
            out.append(x[rows, at] * mask[..., None].astype(x.dtype))
    if isinstance(left, torch.Tensor):
        mask = torch.from_numpy(mask).to(left.device)
    return out[0], out[1], mask


def preference_logits(model: RewardModel, left: torch.Tensor, right: torch.Tensor,
                      mask: torch.Tensor | None = None) -> torch.Tensor:
    """R_k(left) - R_k(right): [K, n] from left/right [n, H, D] (shared) or [K, n, H, D] (per member).

    ``mask`` ([n, H] or [K, n, H] bool, shared by left and right; e.g. from :func:`crop_pairs`)
    restricts each return to the steps where it is True. R_k is the model's segment score: the
    MLP ensemble's return, the Preference Transformer's S(σ)."""
    n = left.shape[-3]
    both = torch.cat([left, right], dim=-3)
    returns = model.segment_returns(both, None if mask is None else torch.cat([mask, mask], dim=-2))
    return returns[:, :n] - returns[:, n:]


def preference_probs(logits: torch.Tensor | np.ndarray, error_rate: float = 0.0):
    """P[left ≻ right] from return differences, under the random-answer error model."""
    if isinstance(logits, np.ndarray):
        p = 1.0 / (1.0 + np.exp(-np.clip(logits, -60, 60)))
    else:
        p = torch.sigmoid(logits)
    return (1.0 - error_rate) * p + error_rate / 2 if error_rate else p


def preference_loss(logits: torch.Tensor, y: torch.Tensor, error_rate: float = 0.0) -> torch.Tensor:
    """Cross-entropy between the predicted and the labelled preference, elementwise."""
    if not error_rate:
        return torch.nn.functional.binary_cross_entropy_with_logits(logits, y, reduction="none")
    p = preference_probs(logits, error_rate)
    return -(y * torch.log(p) + (1 - y) * torch.log1p(-p))


def _evaluate(model: RewardModel, left, right, y, error_rate: float) -> tuple[float, float]:
    """(accuracy of the ensemble-mean preference on non-tie labels, mean loss)."""
    if len(y) == 0:
        return float("nan"), float("nan")
    logits = _ensemble_logits(model, left, right)
    with torch.no_grad():
        loss = preference_loss(logits, y.expand_as(logits), error_rate).mean().item()
        p = preference_probs(logits, error_rate).mean(0)
    decided = y != 0.5
    if not decided.any():
        return float("nan"), loss
    return ((p[decided] > 0.5) == (y[decided] > 0.5)).float().mean().item(), loss


def _ensemble_logits(model: RewardModel, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
    """R_k(left) - R_k(right) [K, n] of full segments, in blocks of 256 pairs, without gradients."""
    with torch.no_grad():
        if len(left) == 0:
            return torch.zeros(model.members, 0, device=model.device)
        return torch.cat([preference_logits(model, left[i:i + 256], right[i:i + 256])
                          for i in range(0, len(left), 256)], dim=1)


def pseudo_labels(model: RewardModel, left: torch.Tensor, right: torch.Tensor,
                  tau: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """SURF's pseudo-labels of unlabelled pairs left/right [m, H, D]: (y [m], 1.0 where the
    ensemble-mean p̄ = mean_k sigmoid(R_k(left) - R_k(right)) is over ½, else 0.0; the confidence
    max(p̄, 1 - p̄) [m]; used [m] bool, confidence > tau)."""
    p = torch.sigmoid(_ensemble_logits(model, left, right)).mean(0)
    confidence = torch.maximum(p, 1 - p)
    return (p > 0.5).to(torch.float32), confidence, confidence > tau


def label_kl(y: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """KL(ỹ ‖ p) between Bernoulli labels ỹ = y (0, 1 or ½) and predictions p, elementwise."""
    p = p.clamp(1e-7, 1 - 1e-7)

    def term(a, b):  # a ln(a / b), with 0 ln 0 = 0
        return torch.where(a > 0, a * torch.log(a.clamp_min(1e-12) / b), torch.zeros_like(a))

    return term(y, p) + term(1 - y, 1 - p)


class _Surf:
    """SURF's pseudo-labelled pairs of unlabelled segments, drawn afresh with every minibatch."""

    def __init__(self, cfg: RewardServiceConfig, segments: np.ndarray, returns: np.ndarray | None,
                 rng: np.random.Generator, device: torch.device | None = None):
        self.cfg = cfg
        self.x = torch.from_numpy(np.ascontiguousarray(segments, np.float32)).to(device)
        self.returns = None if returns is None else np.asarray(returns, np.float64)
        # its own stream, so that the labelled minibatches and crops are drawn as without SURF
        self.rng = rng.spawn(1)[0]
        self.drawn = self.used = self.audited = self.agreed = 0

    def loss(self, net: RewardModel, labelled: int) -> torch.Tensor | None:
        """surf_weight × the BT loss of surf_ratio·``labelled`` fresh pairs' confident pseudo-labels
        (summed over members, averaged over every drawn pair); None when none is confident."""
        cfg, n = self.cfg, len(self.x)
        m = cfg.surf_ratio * labelled
        a = self.rng.integers(0, n, m)
        b = (a + self.rng.integers(1, n, m)) % n           # two distinct segments
        on = self.x.device
        left, right = self.x[torch.from_numpy(a).to(on)], self.x[torch.from_numpy(b).to(on)]
        y, _, used = pseudo_labels(net, left, right, cfg.surf_tau)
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
        return cfg.surf_weight * (per.sum(1) / m).sum()

    @property
    def agreement(self) -> float:
        return self.agreed / self.audited if self.audited else math.nan


class _Rime:
    """RIME's selection of one fit's training labels, epoch by epoch (see the module docstring)."""

    RATE = 0.1          # the paper's code: RunningMeanStd(mode="fixed", lr=0.1) of the trusted KL's max
    MAX_SPREAD = 3.0    # the paper's code: β_t·s_KL is capped at 3

    def __init__(self, cfg: RewardServiceConfig):
        self.cfg = cfg
        self.rho = 0.0          # the running bound on the clean (trusted) KL: from 0, so epoch 1 trusts all
        self.spread = 0.0       # s_KL: the variance of the previous epoch's trusted KL values
        self.lower = math.inf

    def beta(self, epoch: int) -> float:
        c = self.cfg
        if c.epochs <= 1:
            return c.rime_beta_max
        return c.rime_beta_max - (c.rime_beta_max - c.rime_beta_min) * (epoch - 1) / (c.epochs - 1)

    def select(self, net: RewardModel, left, right, y: torch.Tensor, epoch: int) -> np.ndarray:
        """TRUSTED / FLIPPED / DROPPED [n] for labels y [n] of pairs left/right under ``net``."""
        c = self.cfg
        kl = label_kl(y, torch.sigmoid(_ensemble_logits(net, left, right)).mean(0))
        self.lower = (-math.log(max(self.rho, 1e-8)) + c.rime_alpha * self.rho
                      + min(self.beta(epoch) * self.spread, self.MAX_SPREAD))
        # the first tenth of the epochs trains on every label as given: before the net has seen the
        # labels its confidence says nothing about them (a warm-started net is confident about the
        # state-entropy reward, and flipping by it inverted the learned reward)
        warming = epoch <= max(1, c.epochs // 10)
        flip = (kl > c.rime_tau_upper) & (y != 0.5) & (not warming)
        trust = (kl < self.lower) & ~flip
        status = np.full(len(y), DROPPED, np.int8)
        status[trust.cpu().numpy()] = TRUSTED
        status[flip.cpu().numpy()] = FLIPPED
        if trust.any():
            trusted = kl[trust]
            self.rho += (trusted.max().item() - self.rho) * self.RATE
            self.spread = trusted.var(unbiased=False).item()
        return status


def fit(model: RewardModel, data: PairData, cfg: RewardServiceConfig, rng: np.random.Generator,
        unlabelled: np.ndarray | None = None, unlabelled_return: np.ndarray | None = None,
        warm: WarmStartData | None = None) -> FitResult:
    """Train on ``data`` and return the fitted model (a new object; ``model`` is not changed).

    With ``cfg.retrain == "scratch"`` the result is a freshly initialised ensemble of the same
    shape, its input normaliser set from the training inputs; with "finetune" it continues from
    ``model``. Early stopping (``early_stopping_patience``) keeps the epoch with the best accuracy on
    :func:`early_stopping_split`'s share of the training labels, which are then not trained on; the
    held-out labels are only ever evaluated. With ``cfg.crop_max`` each minibatch trains on fresh
    random crops (:func:`draw_crops`, from ``rng``); ``train_loss`` is then the loss on the crops, the
    accuracies are on full segments. ``unlabelled`` [U, H, D] (net inputs of pool segments) feeds
    SURF (``cfg.surf``; ``train_loss`` leaves its term out), ``unlabelled_return`` [U] (their env
    returns) only its audit; RIME (``cfg.rime``) selects the labels of each epoch. With ``warm``
    the model is first warm-started (:func:`warm_start`, not counted in ``seconds``) and the fit
    fine-tunes the result, whatever ``retrain`` says.

    The fit runs on ``cfg.device`` (pbrl.devices: auto is CUDA where torch sees it): the labelled
    pairs go there once, and the fitted model is left there."""
    device = devices.resolve(cfg.device, "reward_service.device")
    warmed = None
    if warm is not None:
        model, warmed = warm_start(model, warm, cfg, rng)
        cfg = dataclasses.replace(cfg, retrain="finetune")
    started = time.perf_counter()
    train = np.flatnonzero(~data.heldout)
    held = np.flatnonzero(data.heldout)
    if len(train) == 0:
        raise ValueError("no training labels (all are held out): label more pairs first")
    stop = train[:0]
    if cfg.early_stopping_patience:
        chosen = early_stopping_split(data, train, cfg.early_stopping_fraction)
        train, stop = train[~chosen], train[chosen]
    left = torch.from_numpy(data.left).to(device)
    right = torch.from_numpy(data.right).to(device)
    y = torch.from_numpy(data.y.astype(np.float32)).to(device)
    tl, tr, ty = left[train], right[train], y[train]
    sl, sr, sy = left[stop], right[stop], y[stop]
    hl, hr, hy = left[held], right[held], y[held]

    if cfg.retrain == "scratch":
        gen = torch.Generator().manual_seed(int(rng.integers(2**62)))
        net = model.fresh(generator=gen).to(device)   # initialised on the CPU: the same on any device
        net.set_input_normaliser(torch.cat([tl, tr]).reshape(-1, net.input_dim))
    else:
        net = copy.deepcopy(model).to(device)
    K, n = net.members, len(train)
    resample = rng.integers(0, n, (K, n)) if cfg.bootstrap else np.tile(np.arange(n), (K, 1))
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    crop = cfg.crop_max > 0
    surf = None
    if cfg.surf and cfg.surf_ratio and unlabelled is not None and len(unlabelled) >= 2:
        surf = _Surf(cfg, unlabelled, unlabelled_return, rng, device)
    rime = _Rime(cfg) if cfg.rime else None
    target, weight, status = ty, None, None

    best = (-math.inf, math.inf)
    best_state = best_status = None
    best_epoch = since_best = 0
    train_loss = float("nan")
    epoch = 0
    for epoch in range(1, cfg.epochs + 1):
        if rime is not None:
            status = rime.select(net, tl, tr, ty, epoch)
            code = torch.from_numpy(status).to(device)
            target = torch.where(code == FLIPPED, 1 - ty, ty)
            weight = (code != DROPPED).to(torch.float32)
        order = np.take_along_axis(resample, np.argsort(rng.random((K, n)), axis=1), axis=1)
        order = torch.from_numpy(order).to(device)
        total = torch.zeros((), dtype=torch.float64, device=device)   # read once an epoch: no sync per step
        for start in range(0, n, cfg.minibatch_size):
            idx = order[:, start:start + cfg.minibatch_size]
            if crop:
                logits = preference_logits(net, *_cropped(tl[idx], tr[idx], cfg, rng))  # [K, b]
            else:
                logits = preference_logits(net, tl[idx], tr[idx])        # [K, b]
            per = preference_loss(logits, target[idx], cfg.error_model_rate)
            if weight is None:
                loss = per.mean(1).sum()
            else:                                  # the epoch's kept labels only
                w = weight[idx]
                loss = ((per * w).sum(1) / w.sum(1).clamp_min(1.0)).sum()
            total += loss.detach().to(torch.float64) * idx.shape[1]
            if surf is not None and (extra := surf.loss(net, idx.shape[1])) is not None:
                loss = loss + extra
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        train_loss = total.item() / (n * K)
        if cfg.early_stopping_patience and len(stop):
            acc, sloss = _evaluate(net, sl, sr, sy, cfg.error_model_rate)
            score = (acc if not math.isnan(acc) else -math.inf, sloss)
            if score[0] > best[0] or (score[0] == best[0] and score[1] < best[1]):
                best, best_state, best_epoch, best_status = score, copy.deepcopy(net.state_dict()), epoch, status
                since_best = 0
            else:
                since_best += 1
                if since_best >= cfg.early_stopping_patience:
                    break
    if best_state is not None:
        net.load_state_dict(best_state)
        status = best_status
    else:
        best_epoch = epoch
    train_acc, _ = _evaluate(net, tl, tr, ty, cfg.error_model_rate)
    held_acc, held_loss = _evaluate(net, hl, hr, hy, cfg.error_model_rate)
    net.num_labels = len(data)
    net.heldout_accuracy = held_acc
    result = FitResult(net, epoch, train_loss, train_acc, held_acc, held_loss, time.perf_counter() - started,
                       best_epoch=best_epoch, early_stopping_labels=len(stop), warm_start=warmed)
    if surf is not None:
        result.pseudo_labels, result.pseudo_pairs = surf.used, surf.drawn
        result.pseudo_label_agreement = surf.agreement
    if status is not None:
        _rime_result(result, data, train, status)
    return result


def _rime_result(result: FitResult, data: PairData, train: np.ndarray, status: np.ndarray) -> None:
    """RIME's counts of the kept epoch's selection, and the audit of its flips (env returns)."""
    result.rime_status = np.full(len(data), NOT_TRAINED, np.int8)
    result.rime_status[train] = status
    result.rime_trusted = int((status == TRUSTED).sum())
    result.rime_flipped = int((status == FLIPPED).sum())
    result.rime_dropped = int((status == DROPPED).sum())
    if data.env_return is not None:
        flipped = train[status == FLIPPED]
        ret = np.asarray(data.env_return, np.float64)[flipped]
        now = 1.0 - data.y[flipped]                 # the label trained on
        result.rime_flips_right = float(((ret[:, 0] > ret[:, 1]) == (now > 0.5))[ret[:, 0] != ret[:, 1]].sum())


def _cropped(left: torch.Tensor, right: torch.Tensor, cfg: RewardServiceConfig, rng: np.random.Generator):
    """A minibatch [K, b, H, D] (member k's pairs in row k) cropped pair by pair: (left, right, mask)."""
    K, b, horizon, dim = left.shape
    lengths, ls, rs = draw_crops(K * b, horizon, cfg.crop_min, cfg.crop_max, rng)
    lc, rc, mask = crop_pairs(left.reshape(K * b, horizon, dim), right.reshape(K * b, horizon, dim),
                              lengths, ls, rs)
    width = lc.shape[1]
    return lc.reshape(K, b, width, dim), rc.reshape(K, b, width, dim), mask.reshape(K, b, width)


def set_output_normaliser(model: RewardEnsemble, inputs: torch.Tensor) -> None:
    """Zero mean, unit std of the ensemble-mean raw reward over ``inputs`` [S, input_dim]."""
    with torch.no_grad():
        set_output_normaliser_from(model, model.raw(inputs))


def set_output_normaliser_from(model: RewardModel, member_rewards: torch.Tensor) -> None:
    """Zero mean, unit std of the ensemble mean of raw rewards [K, S] (any model's, e.g. a
    Preference Transformer's over episode windows: pbrl.nets.preference_transformer.window_rewards)."""
    mean_reward = member_rewards.mean(0)
    std = mean_reward.std(unbiased=False).item() if len(mean_reward) > 1 else 0.0
    model.norm_mean = mean_reward.mean().item() if len(mean_reward) else 0.0
    model.norm_std = std if std > 1e-6 else 1.0


def agreement(predicted: np.ndarray, env_reward: np.ndarray) -> float:
    """Pearson correlation of r̂ with the environment's reward; nan when either is constant."""
    if len(predicted) < 2 or np.std(predicted) < 1e-12 or np.std(env_reward) < 1e-12:
        return float("nan")
    return float(np.corrcoef(predicted, env_reward)[0, 1])


WARM_START_BATCH = 1024   # steps per gradient step of the warm start (RIME's SAC batch on DMC)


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
    r = StateEntropyReward(k)(torch.as_tensor(states, dtype=torch.float32).reshape(len(states), -1),
                              torch.as_tensor(refs, dtype=torch.float32).reshape(len(refs), -1))
    return (r - r.mean()).numpy()


def warm_start(model: RewardEnsemble, data: WarmStartData, cfg: RewardServiceConfig,
               rng: np.random.Generator) -> tuple[RewardEnsemble, WarmStart]:
    """RIME's warm start: a copy of ``model``, its input normaliser set from ``data.inputs``, each
    member's raw r̂ regressed (mean squared error, Adam at ``cfg.lr``) on :func:`intrinsic_reward`
    for ``cfg.rime_warm_start_steps`` steps of WARM_START_BATCH random steps (a draw per member)."""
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


@dataclass
class Refit:
    """A finished background fit: the fit, the agreement of its r̂ with the env reward on recent
    steps, and how many trainable labels it was started with."""

    fit: FitResult
    env_agreement: float
    labels_seen: int


class BackgroundFit:
    """At most one fit at a time, on a daemon thread, so serving never waits for training.

    :meth:`start` one, poll :meth:`collect` from the service's loop; ``running`` stays True until
    its result has been collected."""

    def __init__(self, cfg: RewardServiceConfig):
        self.cfg = cfg
        self._thread: threading.Thread | None = None
        self._results: queue.Queue = queue.Queue()

    @property
    def running(self) -> bool:
        return self._thread is not None

    def start(self, template: RewardEnsemble, data: PairData, recent_inputs: np.ndarray,
              env_reward: np.ndarray, seed: int, labels_seen: int, unlabelled: np.ndarray | None = None,
              unlabelled_return: np.ndarray | None = None, warm: WarmStartData | None = None) -> None:
        """Fit ``template`` to ``data``, then normalise its output over ``recent_inputs`` [S, D]
        and score it against their ``env_reward`` [S]. ``unlabelled`` (with ``unlabelled_return``)
        are pool segments for SURF (:func:`fit`); with ``warm`` the template is first warm-started
        (:func:`warm_start`) and the fit fine-tunes the result, whatever ``retrain`` says."""
        if self.running:
            raise RuntimeError("a fit is already running: collect its result first")
        self._thread = threading.Thread(
            target=self._fit, args=(template, data, recent_inputs, env_reward, seed, labels_seen,
                                    unlabelled, unlabelled_return, warm),
            name="reward-fit", daemon=True)
        self._thread.start()

    def _fit(self, template, data, recent_inputs, env_reward, seed, labels_seen, unlabelled,
             unlabelled_return, warm) -> None:
        try:
            result = fit(template, data, self.cfg, np.random.default_rng(seed), unlabelled,
                         unlabelled_return, warm)
            inputs = torch.from_numpy(recent_inputs).to(result.model.device)
            set_output_normaliser(result.model, inputs)
            with torch.no_grad():
                predicted = result.model.raw(inputs).mean(0).cpu().numpy()
            self._results.put(Refit(result, agreement(predicted, env_reward), labels_seen))
        except Exception as exc:  # handed to the service's thread, which decides what to do
            self._results.put(exc)

    def collect(self) -> Refit | None:
        """The running fit's result once it is done (None before, or when none runs); raises what
        the fit raised."""
        try:
            got = self._results.get_nowait()
        except queue.Empty:
            return None
        self._thread = None
        if isinstance(got, Exception):
            raise got
        return got
