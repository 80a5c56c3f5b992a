"""Fitting the ensemble to scripted labels of a known reward."""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch

from pbrl.config import ConfigError
from pbrl.nets.reward import RewardEnsemble
from reward_service import training
from reward_service.config import RewardServiceConfig
from reward_service.training import (
    BackgroundFit,
    PairData,
    crop_pairs,
    draw_crops,
    fit,
    preference_logits,
    preference_loss,
    segment_inputs,
    set_output_normaliser,
)

torch.set_num_threads(1)

OBS, ACT, H = 6, 2, 50


def linear_pairs(n: int, w: np.ndarray, rng: np.random.Generator):
    """n pairs of random segments [n, H, OBS+ACT] with oracle labels of r(s) = w·s."""
    segs = rng.standard_normal((2 * n, H, OBS + ACT)).astype(np.float32)
    ret = (segs[..., :OBS] @ w).sum(-1)
    return segs[:n], segs[n:], (ret[:n] > ret[n:]).astype(np.float32)


@pytest.mark.timeout(120)
def test_ensemble_learns_a_linear_reward_to_95_percent_heldout_accuracy():
    rng = np.random.default_rng(0)
    w = rng.standard_normal(OBS)
    left, right, y = linear_pairs(600, w, rng)
    heldout = rng.random(600) < 0.2
    cfg = RewardServiceConfig(hidden_sizes=[32, 32], epochs=40, early_stopping_patience=8, lr=1e-2)
    result = fit(RewardEnsemble(OBS, ACT, 3, [32, 32]), PairData(left, right, y, heldout), cfg,
                 np.random.default_rng(1))
    # the 114 held-out labels no longer choose the epoch (a share of the training labels does), so
    # their accuracy is an unselected estimate: 0.92 here, the fresh pairs below 0.955
    assert result.heldout_accuracy >= 0.9, result
    assert result.model.heldout_accuracy == result.heldout_accuracy

    # and on pairs it has never seen
    tl, tr, ty = linear_pairs(1000, w, rng)
    with torch.no_grad():
        p = torch.sigmoid(preference_logits(result.model, torch.from_numpy(tl), torch.from_numpy(tr))).mean(0)
    assert ((p.numpy() > 0.5) == (ty > 0.5)).mean() >= 0.95

    # the normalised reward has zero mean, unit std on recent data and tracks the true reward
    steps = torch.from_numpy(tl.reshape(-1, OBS + ACT))
    set_output_normaliser(result.model, steps)
    _, mean, _ = result.model.predict(steps[:, :OBS], steps[:, OBS:])
    assert abs(mean.mean().item()) < 1e-3 and abs(mean.std(unbiased=False).item() - 1) < 1e-3
    assert np.corrcoef(mean.numpy(), steps[:, :OBS].numpy() @ w)[0, 1] > 0.9


def test_ties_pull_returns_together_and_the_error_model_bounds_the_loss():
    logits = torch.tensor([[4.0, -4.0, 0.0]])
    tie = torch.full((1, 3), 0.5)
    loss = preference_loss(logits, tie)
    assert loss[0, 2] < loss[0, 0] and torch.isclose(loss[0, 0], loss[0, 1])
    # with 10% random answers no prediction is ever certain: a wrong confident one costs <= -ln 0.05
    wrong = preference_loss(torch.tensor([[60.0]]), torch.tensor([[0.0]]), error_rate=0.1)
    assert wrong.item() == pytest.approx(-np.log(0.05), rel=1e-4)
    assert preference_loss(torch.tensor([[60.0]]), torch.tensor([[0.0]])).item() > 50


def seen_by_members(monkeypatch, data: PairData, cfg: RewardServiceConfig, seed: int) -> list[list[np.ndarray]]:
    """Fit with ``cfg`` and return, per epoch, per member, the training pairs (indices into
    ``data``) that member's minibatches held: read from the pairs themselves (pair i carries i in
    left[i, 0, 0]) as they reach the loss, so the reference is what was trained on."""
    calls = []
    real = training.preference_logits

    def spy(model, left, right, mask=None):
        if left.dim() == 4:                      # [K, b, H, D]: a training minibatch, row k member k's
            calls.append(left[:, :, 0, 0].round().long().numpy())
        return real(model, left, right, mask)

    monkeypatch.setattr(training, "preference_logits", spy)
    fit(RewardEnsemble(OBS, ACT, 3, [8]), data, cfg, np.random.default_rng(seed))
    monkeypatch.undo()
    batches = -(-int((~data.heldout).sum()) // cfg.minibatch_size)
    assert len(calls) == cfg.epochs * batches
    return [[np.sort(np.concatenate([c[k] for c in calls[e * batches:(e + 1) * batches]])) for k in range(3)]
            for e in range(cfg.epochs)]


def test_bootstrap_gives_each_member_its_own_resample_of_the_labels(monkeypatch):
    rng = np.random.default_rng(5)
    n = 64
    left, right, y = linear_pairs(n, rng.standard_normal(OBS), rng)
    left[:, 0, 0] = np.arange(n)                 # each pair carries its index
    heldout = np.zeros(n, bool)
    heldout[::8] = True                          # 8 held out: never trained on
    train = np.flatnonzero(~heldout)
    data = PairData(left, right, y, heldout)
    cfg = RewardServiceConfig(hidden_sizes=[8], epochs=3, minibatch_size=16, bootstrap=True)
    seen = seen_by_members(monkeypatch, data, cfg, seed=9)
    first = seen[0]
    for members in seen:
        # one resample per member for the whole fit: the same multiset every epoch
        assert all(np.array_equal(a, b) for a, b in zip(members, first))
    for k, sample in enumerate(first):
        # n draws with replacement from the training labels: as many as there are, only training
        # ones, some twice or more and some left out (all distinct has chance 56!/56^56 ~ 1e-23)
        assert len(sample) == len(train) and set(sample) <= set(train), k
        assert len(np.unique(sample)) < len(train), f"member {k} saw every label once: no resample"
    # the members' resamples differ from each other
    assert not np.array_equal(first[0], first[1]) and not np.array_equal(first[1], first[2])
    assert not np.array_equal(first[0], first[2])
    # and the same generator gives the same resamples
    assert all(np.array_equal(a, b) for a, b in zip(first, seen_by_members(monkeypatch, data, cfg, seed=9)[0]))


def test_without_bootstrap_every_member_sees_every_label_once_per_epoch(monkeypatch):
    rng = np.random.default_rng(5)
    left, right, y = linear_pairs(64, rng.standard_normal(OBS), rng)
    left[:, 0, 0] = np.arange(64)
    data = PairData(left, right, y, np.zeros(64, bool))
    cfg = RewardServiceConfig(hidden_sizes=[8], epochs=2, minibatch_size=16, bootstrap=False)
    for members in seen_by_members(monkeypatch, data, cfg, seed=9):
        assert all(np.array_equal(sample, np.arange(64)) for sample in members)


def test_scratch_refits_are_reproducible_and_finetuning_continues():
    rng = np.random.default_rng(5)
    left, right, y = linear_pairs(64, rng.standard_normal(OBS), rng)
    data = PairData(left, right, y, np.zeros(64, bool))
    cfg = RewardServiceConfig(hidden_sizes=[8], epochs=3, minibatch_size=16)
    base = RewardEnsemble(OBS, ACT, 3, [8])
    a = fit(base, data, cfg, np.random.default_rng(9)).model
    b = fit(base, data, cfg, np.random.default_rng(9)).model
    for pa, pb in zip(a.parameters(), b.parameters()):
        torch.testing.assert_close(pa, pb)
    members, _, _ = a.predict(torch.from_numpy(left[0, :, :OBS]), torch.from_numpy(left[0, :, OBS:]))
    assert (members[0] - members[1]).abs().mean() > 1e-3   # (their initialisations differ too)
    # fine-tuning continues from the given model and leaves it untouched
    before = [p.detach().clone() for p in a.parameters()]
    tuned = fit(a, data, RewardServiceConfig(hidden_sizes=[8], epochs=1, retrain="finetune"),
                np.random.default_rng(2)).model
    assert all(torch.equal(p, q) for p, q in zip(before, a.parameters()))
    assert not all(torch.equal(p, q) for p, q in zip(before, tuned.parameters()))
    torch.testing.assert_close(tuned.in_mean, a.in_mean)


def _collected(fitting: BackgroundFit):
    deadline = time.monotonic() + 60
    while (refit := fitting.collect()) is None:
        assert time.monotonic() < deadline, "the background fit did not finish"
        time.sleep(0.01)
    return refit


@pytest.mark.timeout(120)
def test_a_background_fit_runs_one_at_a_time_and_hands_back_its_result_or_its_error():
    rng = np.random.default_rng(0)
    w = rng.standard_normal(OBS)
    left, right, y = linear_pairs(100, w, rng)
    recent = left.reshape(-1, OBS + ACT)
    fitting = BackgroundFit(RewardServiceConfig(hidden_sizes=[16], epochs=20, lr=1e-2))

    def start(heldout):
        fitting.start(RewardEnsemble(OBS, ACT, 2, [16]), PairData(left, right, y, heldout), recent,
                      recent[:, :OBS] @ w, seed=1, labels_seen=100)

    assert not fitting.running and fitting.collect() is None
    start(np.zeros(100, bool))
    assert fitting.running
    with pytest.raises(RuntimeError, match="already running"):
        start(np.zeros(100, bool))
    refit = _collected(fitting)
    assert not fitting.running and refit.labels_seen == 100 and refit.fit.epochs == 20
    assert refit.env_agreement > 0.5
    _, mean, _ = refit.fit.model.predict(recent[:, :OBS], recent[:, OBS:])
    assert abs(mean.mean().item()) < 1e-3  # the output normaliser is set on the recent steps

    start(np.ones(100, bool))
    with pytest.raises(ValueError, match="no training labels"):
        _collected(fitting)
    assert not fitting.running


def test_segment_inputs_are_the_nets_inputs_of_each_step():
    rng = np.random.default_rng(0)
    obs = rng.standard_normal((3, 5, 2, 3))
    act = rng.integers(0, 4, (3, 5))
    x = segment_inputs(obs, act, state_only=False)
    assert x.dtype == np.float32 and x.shape == (3, 5, 7)
    np.testing.assert_array_equal(x, RewardEnsemble(6, 1).inputs(obs, act[..., None], lead=2).numpy())
    np.testing.assert_array_equal(segment_inputs(obs, act, state_only=True), x[..., :6])


def test_crops_are_windows_of_the_drawn_length_at_independent_offsets():
    rng = np.random.default_rng(3)
    n, horizon, dim = 400, 20, 3
    left = rng.standard_normal((n, horizon, dim)).astype(np.float32)
    right = rng.standard_normal((n, horizon, dim)).astype(np.float32)
    lengths, ls, rs = draw_crops(n, horizon, 5, 12, np.random.default_rng(4))
    assert lengths.shape == ls.shape == rs.shape == (n,)
    assert lengths.min() == 5 and lengths.max() == 12           # uniform over [5, 12]: both ends drawn
    assert set(np.unique(lengths)) == set(range(5, 13))
    assert (ls >= 0).all() and (rs >= 0).all()
    assert (ls + lengths <= horizon).all() and (rs + lengths <= horizon).all()
    # the two offsets are drawn independently: they differ mostly, agree sometimes, and each covers
    # its whole range [0, horizon - H']
    assert 0.5 < (ls != rs).mean() < 1.0
    assert (ls == horizon - lengths).any() and (ls == 0).any() and (rs == horizon - lengths).any()
    assert abs(np.corrcoef(ls, rs)[0, 1]) < 0.2
    # the same generator state gives the same crops
    again = draw_crops(n, horizon, 5, 12, np.random.default_rng(4))
    assert all(np.array_equal(a, b) for a, b in zip((lengths, ls, rs), again))
    # a crop longer than the segment is clipped to it
    assert (draw_crops(10, 4, 3, 9, rng)[0] <= 4).all()

    for as_tensor in (False, True):
        lin, rin = (torch.from_numpy(left), torch.from_numpy(right)) if as_tensor else (left, right)
        lc, rc, mask = crop_pairs(lin, rin, lengths, ls, rs)
        assert isinstance(lc, torch.Tensor) == as_tensor and isinstance(mask, torch.Tensor) == as_tensor
        lc, rc, mask = (np.asarray(x) for x in (lc, rc, mask))
        assert lc.shape == rc.shape == (n, 12, dim) and mask.shape == (n, 12) and mask.dtype == bool
        for i in range(n):                                          # the plain reference
            h = lengths[i]
            np.testing.assert_array_equal(lc[i, :h], left[i, ls[i]:ls[i] + h])
            np.testing.assert_array_equal(rc[i, :h], right[i, rs[i]:rs[i] + h])
            assert (lc[i, h:] == 0).all() and (rc[i, h:] == 0).all()
            assert mask[i, :h].all() and not mask[i, h:].any()


def test_the_return_of_a_crop_is_the_sum_over_its_own_steps():
    rng = np.random.default_rng(0)
    left, right, _ = linear_pairs(8, rng.standard_normal(OBS), rng)
    model = RewardEnsemble(OBS, ACT, 2, [8])
    lengths, ls, rs = draw_crops(8, H, 3, 30, rng)
    lc, rc, mask = crop_pairs(torch.from_numpy(left), torch.from_numpy(right), lengths, ls, rs)
    with torch.no_grad():
        got = preference_logits(model, lc, rc, mask)
        per_member = preference_logits(model, lc.expand(2, -1, -1, -1), rc.expand(2, -1, -1, -1),
                                       mask.expand(2, -1, -1))
        for i in range(8):
            h = lengths[i]
            want = preference_logits(model, torch.from_numpy(left[i:i + 1, ls[i]:ls[i] + h]),
                                     torch.from_numpy(right[i:i + 1, rs[i]:rs[i] + h]))
            torch.testing.assert_close(got[:, i:i + 1], want)
    torch.testing.assert_close(per_member, got)


@pytest.mark.timeout(120)
def test_a_fit_on_cropped_pairs_still_ranks_full_segments():
    # labels from the full returns, training on crops of 25..50 of the 50 steps: the crops' returns
    # only partly decide the label, yet the fit ranks full segments nearly as well (no crop: ~0.98)
    rng = np.random.default_rng(0)
    w = rng.standard_normal(OBS)
    left, right, y = linear_pairs(1000, w, rng)
    heldout = rng.random(1000) < 0.2
    data = PairData(left, right, y, heldout)
    cfg = RewardServiceConfig(hidden_sizes=[32, 32], epochs=40, early_stopping_patience=8, lr=1e-2,
                              crop_min=25, crop_max=50)
    result = fit(RewardEnsemble(OBS, ACT, 3, [32, 32]), data, cfg, np.random.default_rng(1))
    assert result.heldout_accuracy >= 0.92, result
    tl, tr, ty = linear_pairs(1000, w, rng)
    with torch.no_grad():
        p = torch.sigmoid(preference_logits(result.model, torch.from_numpy(tl), torch.from_numpy(tr))).mean(0)
    assert ((p.numpy() > 0.5) == (ty > 0.5)).mean() >= 0.92

    # reproducible from the fit's generator, and the crops do change the training
    small = dict(hidden_sizes=[8], epochs=2, minibatch_size=128)
    cropped = RewardServiceConfig(**small, crop_min=25, crop_max=50)
    a = fit(RewardEnsemble(OBS, ACT, 2, [8]), data, cropped, np.random.default_rng(1)).model
    b = fit(RewardEnsemble(OBS, ACT, 2, [8]), data, cropped, np.random.default_rng(1)).model
    for pa, pb in zip(a.parameters(), b.parameters()):
        torch.testing.assert_close(pa, pb)
    full = fit(RewardEnsemble(OBS, ACT, 2, [8]), data, RewardServiceConfig(**small), np.random.default_rng(1)).model
    assert not all(torch.equal(p, q) for p, q in zip(a.parameters(), full.parameters()))


def test_crop_settings_are_checked_by_name():
    assert RewardServiceConfig(crop_min=1, crop_max=50).crop_max == 50
    assert RewardServiceConfig(crop_min=10, crop_max=10, segment_length=10).crop_min == 10
    for bad in ({"crop_min": 5}, {"crop_max": 5}, {"crop_min": 6, "crop_max": 5},
                {"crop_min": 1, "crop_max": 51}, {"crop_min": -1, "crop_max": 5},
                {"crop_min": 20, "crop_max": 30, "segment_length": 25}):
        with pytest.raises(ConfigError, match="crop_min and crop_max"):
            RewardServiceConfig(**bad)
