"""Fitting the ensemble to preference labels (Bradley-Terry cross-entropy).

    P̂_k[σ⁰ ≻ σ¹] = sigmoid(R_k(σ⁰) - R_k(σ¹)),  R_k(σ) = Σ_t r̂_k(s_t, a_t)

optionally under the random-answer error model P = (1 - ε) P̂ + ε/2. Labels y are P[σ⁰ ≻ σ¹]:
1, 0 or 0.5 for a tie. With ``model: transformer`` (offline refits) R_k is member k's Preference
Transformer score S(σ) (pbrl.nets.preference_transformer); all below applies to it (and every fit
method but RIME's warm start). Each member trains on its own bootstrap resample of the training
labels (or all of them) in its own minibatch order; held-out labels are never trained on, and never
choose anything: with early stopping a fixed share of the *training* labels (``early_stopping_fraction``,
chosen by query id) picks the epoch instead of being trained on, and the held-out accuracy reported
is of the untouched held-out set.

With temporal cropping (SURF, QPA; ``crop_min``/``crop_max``) each training pair of a minibatch is
replaced by random sub-segments of one drawn length H' ∈ [crop_min, crop_max], cut at independent
offsets from σ⁰ and σ¹, with the pair's label; R_k of a crop is the sum over its H' steps.
Held-out (and train) accuracy is always measured on the full segments.

What a method such as SURF or RIME adds to the fit (labels and weights per epoch, a term per
minibatch, a step before the fit, its metrics) is a reward-fit method of
reward_service/fit_methods/, one file each; :func:`fit` runs those the config turns on.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import queue
import threading
import time
import zlib
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from pbrl import devices
from pbrl.nets.reward import RewardEnsemble
from pbrl.nets.reward_models import RewardModel, flat_inputs
from pbrl.bus.schema import PreferenceQuery, unpack
from reward_service import fit_methods
from reward_service.fit_methods import Minibatch, TrainingLabels

if TYPE_CHECKING:   # the config composes the fit methods' settings, whose files import this one
    from reward_service.config import RewardServiceConfig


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
    method_metrics: dict[str, Any] = field(default_factory=dict)  # each fit method's that ran, by name

    def metrics_of(self, method: str) -> Any:
        """The metrics of the fit method named ``method``: its defaults where it did not run."""
        got = self.method_metrics.get(method)
        return got if got is not None else fit_methods.registered()[method].Metrics()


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
    logits = ensemble_logits(model, left, right)
    with torch.no_grad():
        loss = preference_loss(logits, y.expand_as(logits), error_rate).mean().item()
        p = preference_probs(logits, error_rate).mean(0)
    decided = y != 0.5
    if not decided.any():
        return float("nan"), loss
    return ((p[decided] > 0.5) == (y[decided] > 0.5)).float().mean().item(), loss


def ensemble_logits(model: RewardModel, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
    """R_k(left) - R_k(right) [K, n] of full segments, in blocks of 256 pairs, without gradients."""
    with torch.no_grad():
        if len(left) == 0:
            return torch.zeros(model.members, 0, device=model.device)
        return torch.cat([preference_logits(model, left[i:i + 256], right[i:i + 256])
                          for i in range(0, len(left), 256)], dim=1)


def fit(model: RewardModel, data: PairData, cfg: RewardServiceConfig, rng: np.random.Generator,
        given: dict[str, Any] | None = None) -> FitResult:
    """Train on ``data`` and return the fitted model (a new object; ``model`` is not changed).

    With ``cfg.retrain == "scratch"`` the result is a freshly initialised ensemble of the same
    shape, its input normaliser set from the training inputs; with "finetune" it continues from
    ``model``. Early stopping (``early_stopping_patience``) keeps the epoch with the best accuracy on
    :func:`early_stopping_split`'s share of the training labels, which are then not trained on; the
    held-out labels are only ever evaluated. With ``cfg.crop_max`` each minibatch trains on fresh
    random crops (:func:`draw_crops`, from ``rng``); ``train_loss`` is then the loss on the crops
    (without the fit methods' terms), the accuracies are on full segments. The fit methods the
    config turns on (reward_service.fit_methods) run their hooks; ``given`` hands them what they
    need by name (e.g. SURF's unlabelled segments); a method's step before the fit (RIME's warm
    start) is not counted in ``seconds``, and the fit fine-tunes the model it returns whatever
    ``retrain`` says.

    The fit runs on ``cfg.device`` (pbrl.devices: auto is CUDA where torch sees it): the labelled
    pairs go there once, and the fitted model is left there."""
    device = devices.resolve(cfg.device, "reward_service.device")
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
    labels = TrainingLabels(data, train, left[train], right[train], y[train])
    tl, tr, ty = labels.left, labels.right, labels.y
    methods = fit_methods.build(cfg, labels, given or {}, rng)
    for method in methods:
        if (started_from := method.before_fit(model, rng)) is not None:
            model, cfg = started_from, dataclasses.replace(cfg, retrain="finetune")
    started = time.perf_counter()

    if cfg.retrain == "scratch":
        gen = torch.Generator().manual_seed(int(rng.integers(2**62)))
        net = model.fresh(generator=gen).to(device)   # initialised on the CPU: the same on any device
        net.set_input_normaliser(torch.cat([tl, tr]).reshape(-1, net.input_dim))
    else:
        net = copy.deepcopy(model).to(device)
    K, n = net.members, len(train)
    resample = rng.integers(0, n, (K, n)) if cfg.bootstrap else np.tile(np.arange(n), (K, 1))
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    early = (_EarlyStopping(cfg, left[stop], right[stop], y[stop])
             if cfg.early_stopping_patience and len(stop) else None)
    train_loss = float("nan")
    epoch = 0
    for epoch in range(1, cfg.epochs + 1):
        target, weight = ty, None
        for method in methods:
            target, weight = method.epoch_labels(net, epoch, target, weight)
        order = np.take_along_axis(resample, np.argsort(rng.random((K, n)), axis=1), axis=1)
        train_loss = _train_epoch(net, opt, labels, torch.from_numpy(order).to(device), target, weight,
                                  methods, cfg, rng)
        if early is None or early.improved(net, epoch):
            for method in methods:
                method.keep_epoch()
        elif early.exhausted:
            break
    best_epoch = epoch
    if early is not None and early.state is not None:
        net.load_state_dict(early.state)
        best_epoch = early.epoch
    train_acc, _ = _evaluate(net, tl, tr, ty, cfg.error_model_rate)
    held_acc, held_loss = _evaluate(net, left[held], right[held], y[held], cfg.error_model_rate)
    net.num_labels = len(data)
    net.heldout_accuracy = held_acc
    return FitResult(net, epoch, train_loss, train_acc, held_acc, held_loss, time.perf_counter() - started,
                     best_epoch=best_epoch, early_stopping_labels=len(stop),
                     method_metrics={m.name: m.metrics() for m in methods})


def _train_epoch(net: RewardModel, opt: torch.optim.Optimizer, labels: TrainingLabels, order: torch.Tensor,
                 target: torch.Tensor, weight: torch.Tensor | None, methods: list, cfg: RewardServiceConfig,
                 rng: np.random.Generator) -> float:
    """One pass over the training labels in ``order`` [K, n] (row k: member k's), minibatch by
    minibatch, on ``target`` (weighted by ``weight``) plus the methods' terms; the mean BT loss."""
    K, n = order.shape
    total = torch.zeros((), dtype=torch.float64, device=order.device)   # read once an epoch: no sync per step
    for start in range(0, n, cfg.minibatch_size):
        idx = order[:, start:start + cfg.minibatch_size]
        left, right = labels.left[idx], labels.right[idx]
        pairs = _cropped(left, right, cfg, rng) if cfg.crop_max else (left, right, None)
        logits = preference_logits(net, *pairs)        # [K, b]
        per = preference_loss(logits, target[idx], cfg.error_model_rate)
        if weight is None:
            loss = per.mean(1).sum()
        else:
            w = weight[idx]
            loss = ((per * w).sum(1) / w.sum(1).clamp_min(1.0)).sum()
        total += loss.detach().to(torch.float64) * idx.shape[1]
        batch = Minibatch(idx, *pairs, logits)
        for method in methods:
            if (extra := method.minibatch_loss(net, batch)) is not None:
                loss = loss + extra
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    return total.item() / (n * K)


class _EarlyStopping:
    """The epoch of the best accuracy (then loss) on the early-stopping labels, its weights, and
    whether ``early_stopping_patience`` epochs have passed without a better one."""

    def __init__(self, cfg: RewardServiceConfig, left: torch.Tensor, right: torch.Tensor, y: torch.Tensor):
        self.patience, self.error_rate = cfg.early_stopping_patience, cfg.error_model_rate
        self.left, self.right, self.y = left, right, y
        self.best, self.state, self.epoch, self.since = (-math.inf, math.inf), None, 0, 0

    def improved(self, net: RewardModel, epoch: int) -> bool:
        """Whether ``net`` after ``epoch`` is the best yet (its weights are then kept)."""
        acc, loss = _evaluate(net, self.left, self.right, self.y, self.error_rate)
        score = (acc if not math.isnan(acc) else -math.inf, loss)
        if score[0] > self.best[0] or (score[0] == self.best[0] and score[1] < self.best[1]):
            self.best, self.state, self.epoch, self.since = score, copy.deepcopy(net.state_dict()), epoch, 0
            return True
        self.since += 1
        return False

    @property
    def exhausted(self) -> bool:
        return self.since >= self.patience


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
              env_reward: np.ndarray, seed: int, labels_seen: int, given: dict[str, Any] | None = None) -> None:
        """Fit ``template`` to ``data``, then normalise its output over ``recent_inputs`` [S, D]
        and score it against their ``env_reward`` [S]. ``given``: what the fit methods are handed,
        by name (:func:`fit`)."""
        if self.running:
            raise RuntimeError("a fit is already running: collect its result first")
        self._thread = threading.Thread(
            target=self._fit, args=(template, data, recent_inputs, env_reward, seed, labels_seen, given),
            name="reward-fit", daemon=True)
        self._thread.start()

    def _fit(self, template, data, recent_inputs, env_reward, seed, labels_seen, given) -> None:
        try:
            result = fit(template, data, self.cfg, np.random.default_rng(seed), given)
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
