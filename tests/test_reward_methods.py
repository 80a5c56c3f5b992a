"""The reward-learning methods of the reward service's fit: SURF's pseudo-labels, RIME's denoising
and warm start, and early stopping that never looks at the held-out labels.

The data is a synthetic linear reward r(s) = w·s, as in test_reward_training.py; the figures the
claims rest on were measured with these very tests' seeds and are written next to each bound.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch

from labeler.config import LabelerConfig
from labeler.teachers import choose, key_rng
from pbrl.bus import schema as S
from pbrl.config import ConfigError
from pbrl.nets.reward import RewardEnsemble
from reward_service.config import RewardServiceConfig
from reward_service.fit_methods.rime import DROPPED, FLIPPED, NOT_TRAINED, TRUSTED, WarmStartData, warm_start
from reward_service.fit_methods.surf import UnlabelledSegments, pseudo_labels
from reward_service.pool import SegmentPool
from reward_service.training import BackgroundFit, PairData, early_stopping_split, fit, is_heldout

torch.set_num_threads(1)

OBS, ACT, H = 6, 2, 50


def iid_segments(n: int, rng: np.random.Generator) -> np.ndarray:
    """Segments [n, H, OBS+ACT] of independent standard normal steps (test_reward_training's)."""
    return rng.standard_normal((n, H, OBS + ACT)).astype(np.float32)


def trajectory_segments(n: int, rng: np.random.Generator) -> np.ndarray:
    """Segments [n, H, OBS+ACT] that look more like behaviour: a per-segment offset (where the agent
    is, std 0.5) plus AR(1) steps (φ = 0.9, unit variance), so nearby steps are alike."""
    offset = 0.5 * rng.standard_normal((n, 1, OBS + ACT))
    noise = rng.standard_normal((n, H, OBS + ACT))
    x = np.empty_like(noise)
    x[:, 0] = noise[:, 0]
    for t in range(1, H):
        x[:, t] = 0.9 * x[:, t - 1] + np.sqrt(1 - 0.9 ** 2) * noise[:, t]
    return (offset + x).astype(np.float32)


def returns(segs: np.ndarray, w: np.ndarray) -> np.ndarray:
    return (segs[..., :OBS] @ w).sum(-1)


def accuracy(model: RewardEnsemble, left: np.ndarray, right: np.ndarray, w: np.ndarray) -> float:
    """The ensemble-mean preference's agreement with the true one on fresh pairs."""
    with torch.no_grad():
        lr = model.segment_returns(torch.from_numpy(left)) - model.segment_returns(torch.from_numpy(right))
    p = torch.sigmoid(lr).mean(0).numpy()
    return float(((p > 0.5) == (returns(left, w) > returns(right, w))).mean())


# ---------------------------------------------------------------- SURF

def test_pseudo_labels_are_the_ensemble_mean_preference_and_only_those_above_tau():
    rng = np.random.default_rng(0)
    w = rng.standard_normal(OBS)
    segs = iid_segments(400, rng)
    r = returns(segs, w)
    data = PairData(segs[:200], segs[200:], (r[:200] > r[200:]).astype(np.float32), np.zeros(200, bool))
    model = fit(RewardEnsemble(OBS, ACT, 3, [16]), data,
                RewardServiceConfig(hidden_sizes=[16], epochs=20, lr=1e-2), np.random.default_rng(1)).model
    left, right = torch.from_numpy(iid_segments(2000, rng)), torch.from_numpy(iid_segments(2000, rng))
    # the reference: each member's return difference, its own sigmoid, their mean
    with torch.no_grad():
        diff = (model.segment_returns(left) - model.segment_returns(right)).double()
    p = (1 / (1 + torch.exp(-diff))).mean(0)
    confidence = torch.maximum(p, 1 - p)
    for tau in (0.9, 0.99):
        y, conf, used = pseudo_labels(model, left, right, tau)
        torch.testing.assert_close(conf.double(), confidence, rtol=0, atol=1e-5)
        assert torch.equal(y, (p > 0.5).float())
        assert (conf[used] > tau).all() and (conf[~used] <= tau).all()
        differ = used != (confidence > tau)          # float32 against float64: only at the boundary
        assert ((confidence - tau).abs()[differ] < 1e-5).all()
        assert 0.05 < used.float().mean() < 0.95, (tau, used.float().mean())   # some of each
    # the confident ones are mostly right (an audit, as the fit's own)
    _, _, used = pseudo_labels(model, left, right, 0.99)
    truth = returns(left.numpy(), w) > returns(right.numpy(), w)
    assert ((p > 0.5).numpy() == truth)[used.numpy()].mean() > 0.9


def test_pairs_below_tau_never_reach_the_loss_and_surf_leaves_the_labelled_draws_alone():
    rng = np.random.default_rng(2)
    w = rng.standard_normal(OBS)
    segs = iid_segments(80, rng)
    r = returns(segs, w)
    data = PairData(segs[:40], segs[40:], (r[:40] > r[40:]).astype(np.float32), np.zeros(40, bool))
    cfg = dict(hidden_sizes=[8], epochs=6, minibatch_size=16, lr=1e-2, crop_min=30, crop_max=50)
    plain = fit(RewardEnsemble(OBS, ACT, 2, [8]), data, RewardServiceConfig(**cfg), np.random.default_rng(3))
    # unlabelled segments that are all the same: every pair's p̄ is exactly ½, never confident
    same = np.repeat(iid_segments(1, rng), 50, axis=0)
    idle = fit(RewardEnsemble(OBS, ACT, 2, [8]), data, RewardServiceConfig(**cfg, surf=True),
               np.random.default_rng(3), {"surf": UnlabelledSegments(same, np.zeros(50))})
    surf = idle.metrics_of("surf")
    assert surf.pseudo_labels == 0 and surf.pseudo_pairs == 6 * 4 * 40   # epochs × ratio × labels
    for a, b in zip(plain.model.parameters(), idle.model.parameters()):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    # distinct segments: confident pairs are pseudo-labelled and change the fit
    pool = iid_segments(500, rng)
    used = fit(RewardEnsemble(OBS, ACT, 2, [8]), data, RewardServiceConfig(**cfg, surf=True, surf_tau=0.9),
               np.random.default_rng(3), {"surf": UnlabelledSegments(pool, returns(pool, w))})
    surf = used.metrics_of("surf")
    assert 0 < surf.pseudo_labels < surf.pseudo_pairs == 6 * 4 * 40
    assert surf.pseudo_label_agreement > 0.6
    assert not all(torch.equal(a, b) for a, b in zip(plain.model.parameters(), used.model.parameters()))
    # without unlabelled segments (or with surf_ratio 0) SURF is off
    none = fit(RewardEnsemble(OBS, ACT, 2, [8]), data, RewardServiceConfig(**cfg, surf=True, surf_ratio=0),
               np.random.default_rng(3), {"surf": UnlabelledSegments(pool, returns(pool, w))})
    surf = none.metrics_of("surf")
    assert surf.pseudo_pairs == 0 and np.isnan(surf.pseudo_label_agreement)


@pytest.mark.timeout(60)
def test_surf_improves_heldout_accuracy_at_20_labels_with_plenty_of_unlabelled_segments():
    # 20 labels, 2000 unlabelled pool segments, SURF's defaults (μ = 4, τ = 0.99, λ = 1). Measured
    # on 2000 fresh pairs, seeds 0-4: plain 0.826 0.808 0.826 0.692 0.850, SURF 0.826 0.820 0.828
    # 0.702 0.873: a gain of +0.9 points on average (+0.1 .. +2.3; over 10 seeds +1.0 ± 0.8, none
    # negative). On i.i.d. steps (test_reward_training's data) the gain is +0.25 ± 0.7 points over
    # 10 seeds, 6 of them positive: little to exploit where every step is independent noise.
    gains = []
    for seed in range(5):
        rng = np.random.default_rng(seed)
        w = rng.standard_normal(OBS)
        labelled = trajectory_segments(40, rng)
        r = returns(labelled, w)
        data = PairData(labelled[:20], labelled[20:], (r[:20] > r[20:]).astype(np.float32), np.zeros(20, bool))
        pool = trajectory_segments(2000, rng)
        test = trajectory_segments(4000, rng)
        got = []
        for surf in (False, True):
            cfg = RewardServiceConfig(hidden_sizes=[32, 32], epochs=50, lr=1e-2, surf=surf)
            result = fit(RewardEnsemble(OBS, ACT, 3, [32, 32]), data, cfg, np.random.default_rng(seed + 100),
                         {"surf": UnlabelledSegments(pool, returns(pool, w))})
            got.append(accuracy(result.model, test[:2000], test[2000:], w))
        surf = result.metrics_of("surf")
        assert surf.pseudo_labels > 0 and surf.pseudo_label_agreement > 0.7, result
        gains.append(got[1] - got[0])
    assert np.mean(gains) >= 0.005, gains
    assert min(gains) > -0.005, gains


# ---------------------------------------------------------------- RIME

def mistaken_labels(left: np.ndarray, right: np.ndarray, w: np.ndarray, epsilon: float, seed: int):
    """The scripted mistake teacher's labels (labeler.teachers.choose) and which of them are wrong."""
    cfg = LabelerConfig(teacher="mistake", epsilon=epsilon, seed=seed)
    r0, r1 = left[..., :OBS] @ w, right[..., :OBS] @ w                 # per-step rewards [n, H]
    choices = [choose(cfg, a, b, key_rng(seed, f"q{i}")) for i, (a, b) in enumerate(zip(r0, r1))]
    y = np.array([1.0 if c == S.Choice.LEFT else 0.0 for c in choices], np.float32)
    return y, y != (r0.sum(1) > r1.sum(1))


@pytest.mark.timeout(90)
def test_rime_drops_or_flips_most_wrong_labels_keeps_the_right_ones_and_beats_plain_bt():
    # 300 labels of the mistake teacher at ε = 0.3 (290 trained on), the paper's code's defaults
    # (α 0.5, β 3 -> 1, τ_upper 3 ln 10) and the service's lr (1e-3), 30 epochs. Measured, seeds 0-2:
    # wrong labels dropped or flipped 0.70 0.79 0.80, right labels kept (trusted) 0.94 0.96 0.95,
    # every flip right (13, 17, 16); accuracy on 2000 fresh pairs plain 0.728 0.798 0.778, RIME 0.856
    # 0.863 0.867 (+9.4 points on average, +6.5 at least). With s_KL the std of all this epoch's KL
    # values (instead of the variance of the trusted ones, as the paper's code has it) RIME caught
    # only 27-36% of the wrong labels (+1 to +6 points); with the std of the trusted ones 56-81%.
    caught, kept, gains = [], [], []
    for seed in range(3):
        rng = np.random.default_rng(seed)
        w = rng.standard_normal(OBS)
        left, right = iid_segments(300, rng), iid_segments(300, rng)
        y, wrong = mistaken_labels(left, right, w, 0.3, seed)
        assert 0.25 < wrong.mean() < 0.35
        env_return = np.stack([returns(left, w), returns(right, w)], 1)
        heldout = np.zeros(300, bool)
        heldout[:10] = True                                   # never trained on, never selected
        data = PairData(left, right, y, heldout, env_return=env_return)
        test = iid_segments(4000, rng)
        cfg = dict(hidden_sizes=[32, 32], epochs=30, lr=1e-3)
        plain = fit(RewardEnsemble(OBS, ACT, 3, [32, 32]), data, RewardServiceConfig(**cfg),
                    np.random.default_rng(seed + 100))
        rime = fit(RewardEnsemble(OBS, ACT, 3, [32, 32]), data, RewardServiceConfig(**cfg, rime=True),
                   np.random.default_rng(seed + 100))
        selected = rime.metrics_of("rime")
        status = selected.status
        assert (status[heldout] == NOT_TRAINED).all() and (status[~heldout] != NOT_TRAINED).all()
        train = ~heldout
        caught.append(np.isin(status[train & wrong], (FLIPPED, DROPPED)).mean())
        kept.append((status[train & ~wrong] == TRUSTED).mean())
        assert selected.trusted + selected.flipped + selected.dropped == train.sum()
        assert selected.flipped == (status == FLIPPED).sum() and selected.dropped == (status == DROPPED).sum()
        # the audit: a flip is right when the flipped label is the true preference
        flipped = status == FLIPPED
        truly_left = env_return[flipped, 0] > env_return[flipped, 1]
        assert selected.flips_right == ((1 - y[flipped]) == truly_left).sum()
        assert plain.metrics_of("rime").status is None and plain.metrics_of("rime").trusted == 0
        gains.append(accuracy(rime.model, test[:2000], test[2000:], w)
                     - accuracy(plain.model, test[:2000], test[2000:], w))
    assert np.mean(caught) >= 0.6 and min(caught) >= 0.5, caught
    assert np.mean(kept) >= 0.9 and min(kept) >= 0.85, kept
    assert np.mean(gains) >= 0.05 and min(gains) > 0.02, gains


def test_rime_trusts_everything_in_the_first_epoch_and_never_flips_a_tie():
    rng = np.random.default_rng(4)
    left, right = iid_segments(30, rng), iid_segments(30, rng)
    y = np.full(30, 0.5, np.float32)
    one = fit(RewardEnsemble(OBS, ACT, 2, [8]), PairData(left, right, y, np.zeros(30, bool)),
              RewardServiceConfig(hidden_sizes=[8], epochs=1, rime=True),
              np.random.default_rng(0)).metrics_of("rime")
    assert one.trusted == 30 and one.flipped == 0       # ρ starts at 0: −ln ρ is huge
    many = fit(RewardEnsemble(OBS, ACT, 2, [8]), PairData(left, right, y, np.zeros(30, bool)),
               RewardServiceConfig(hidden_sizes=[8], epochs=20, lr=1e-2, rime=True, rime_tau_upper=0.01),
               np.random.default_rng(0)).metrics_of("rime")
    assert many.flipped == 0 and np.isnan(many.flips_right)   # ties stay ties; no env returns


# ---------------------------------------------------------------- RIME's warm start

def brute_force_intrinsic(states: np.ndarray, refs: np.ndarray, k: int) -> np.ndarray:
    """log(1 + distance to the k-th nearest reference), by sorting every distance."""
    d = np.sqrt(((states[:, None, :].astype(np.float64) - refs[None, :, :]) ** 2).sum(-1))
    return np.log(1 + np.sort(d, axis=1)[:, k - 1])


def pooled_steps(n: int, rng: np.random.Generator):
    """Steps of an uneven pool: half the states in a tight cluster, half spread out."""
    scale = np.where(rng.random((n, 1)) < 0.5, 0.3, 1.5)
    states = (rng.standard_normal((n, OBS)) * scale).astype(np.float32)
    return states, rng.standard_normal((n, ACT)).astype(np.float32)


@pytest.mark.timeout(60)
def test_warm_start_regresses_the_ensemble_on_the_state_entropy_reward_and_the_first_fit_starts_there():
    rng = np.random.default_rng(0)
    states, actions = pooled_steps(3000, rng)
    refs, _ = pooled_steps(3000, rng)
    inputs = np.concatenate([states, actions], 1)
    cfg = RewardServiceConfig(hidden_sizes=[32, 32], rime_warm_start_steps=300)
    fresh = RewardEnsemble(OBS, ACT, 3, [32, 32], generator=torch.Generator().manual_seed(0))
    warmed, record = warm_start(fresh, WarmStartData(inputs, states, refs), cfg, np.random.default_rng(1))
    truth = brute_force_intrinsic(states, refs, 5)

    def correlation(model):
        with torch.no_grad():
            predicted = model.raw(torch.from_numpy(inputs)).mean(0).numpy()
        return np.corrcoef(predicted, truth)[0, 1]

    # measured: 0.99 after 300 steps (0.97 after 100); the fresh net: about 0
    assert correlation(warmed) > 0.8 and abs(correlation(fresh)) < 0.5
    assert record.steps == 300 and record.correlation == pytest.approx(correlation(warmed), abs=1e-3)
    torch.testing.assert_close(warmed.in_mean, torch.from_numpy(inputs).mean(0))
    assert all(torch.equal(a, b) for a, b in zip(fresh.parameters(),
               RewardEnsemble(OBS, ACT, 3, [32, 32], generator=torch.Generator().manual_seed(0)).parameters()))

    # the first preference fit fine-tunes the warm-started net even with retrain=scratch: after a
    # short fit on 10 labels the reward still carries the intrinsic one
    w = rng.standard_normal(OBS)
    segs = iid_segments(20, rng)
    r = returns(segs, w)
    data = PairData(segs[:10], segs[10:], (r[:10] > r[10:]).astype(np.float32), np.zeros(10, bool))
    fitting = BackgroundFit(RewardServiceConfig(hidden_sizes=[32, 32], epochs=2, lr=1e-4, retrain="scratch",
                                                rime_warm_start_steps=300))
    for warm in (WarmStartData(inputs, states, refs), None):
        fitting.start(fresh, data, inputs, inputs[:, 0], seed=1, labels_seen=10,
                      given={"rime_warm_start": warm})
        deadline = time.monotonic() + 60
        while (refit := fitting.collect()) is None:
            assert time.monotonic() < deadline
            time.sleep(0.01)
        if warm is not None:
            warmed = refit.fit.metrics_of("rime_warm_start")
            assert warmed.correlation > 0.8 and correlation(refit.fit.model) > 0.8
        else:                                                  # no warm start: from scratch
            assert "rime_warm_start" not in refit.fit.method_metrics and abs(correlation(refit.fit.model)) < 0.5


# ---------------------------------------------------------------- early stopping

def test_early_stopping_chooses_its_epoch_without_the_heldout_labels():
    rng = np.random.default_rng(0)
    w = rng.standard_normal(OBS)
    segs = iid_segments(400, rng)
    r = returns(segs, w)
    y = (r[:200] > r[200:]).astype(np.float32)
    ids = np.array([f"q{i:04d}" for i in range(200)], object)
    heldout = np.array([is_heldout(q, 0.2) for q in ids])
    cfg = RewardServiceConfig(hidden_sizes=[16], epochs=60, lr=3e-2, early_stopping_patience=3)

    def fitted(labels):
        return fit(RewardEnsemble(OBS, ACT, 2, [16]), PairData(segs[:200], segs[200:], labels, heldout, ids=ids),
                   cfg, np.random.default_rng(5))

    base = fitted(y)
    assert base.best_epoch < base.epochs < 60, (base.best_epoch, base.epochs)   # it did stop early
    assert base.early_stopping_labels == early_stopping_split(
        PairData(segs[:200], segs[200:], y, heldout, ids=ids), np.flatnonzero(~heldout), 0.1).sum() > 0
    # scrambled or inverted held-out labels: the same epochs, the same weights; only the reported
    # held-out accuracy moves
    scrambled = y.copy()
    scrambled[heldout] = rng.permutation(y[heldout])
    inverted = y.copy()
    inverted[heldout] = 1 - y[heldout]
    for labels in (scrambled, inverted):
        other = fitted(labels)
        assert (other.epochs, other.best_epoch) == (base.epochs, base.best_epoch)
        for a, b in zip(base.model.parameters(), other.model.parameters()):
            torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert fitted(inverted).heldout_accuracy == pytest.approx(1 - base.heldout_accuracy, abs=1e-6)


def test_the_early_stopping_share_is_fixed_by_query_id_and_disjoint_from_the_heldout_labels():
    ids = np.array([f"run-a/q{i}" for i in range(2000)], object)
    heldout = np.array([is_heldout(q, 0.1) for q in ids])
    train = np.flatnonzero(~heldout)
    data = PairData(np.zeros((2000, 1, 1)), np.zeros((2000, 1, 1)), np.zeros(2000), heldout, ids=ids)
    chosen = early_stopping_split(data, train, 0.1)
    assert 0.08 < chosen.mean() < 0.12                       # its own hash: not the held-out ones again
    # a label's role does not change as labels arrive
    later = early_stopping_split(data, train[:500], 0.1)
    np.testing.assert_array_equal(later, chosen[:500])
    # tiny sets: at least one chooses, at least one trains; a single label trains
    assert early_stopping_split(data, train[:2], 0.1).sum() == 1
    assert early_stopping_split(data, train[:1], 0.1).sum() == 0
    assert early_stopping_split(data, train, 0.0).sum() == 0
    # without ids the pairs' contents decide, reproducibly
    rng = np.random.default_rng(0)
    anon = PairData(iid_segments(100, rng), iid_segments(100, rng), np.zeros(100), np.zeros(100, bool))
    picked = early_stopping_split(anon, np.arange(100), 0.2)
    np.testing.assert_array_equal(picked, early_stopping_split(anon, np.arange(100), 0.2))
    assert 0.1 < picked.mean() < 0.3


# ---------------------------------------------------------------- config and pool

def test_method_settings_are_checked_by_name():
    cfg = RewardServiceConfig()
    assert (cfg.surf, cfg.surf_ratio, cfg.surf_tau, cfg.surf_weight, cfg.rime, cfg.rime_alpha) == \
        (False, 4, 0.99, 1.0, False, 0.5)
    assert cfg.rime_tau_upper == pytest.approx(3 * np.log(10)) and cfg.early_stopping_fraction == 0.1
    for bad, name in (({"surf_tau": 1.0}, "surf_tau"), ({"surf_tau": 0.4}, "surf_tau"),
                      ({"surf_ratio": -1}, "surf_ratio"), ({"surf_weight": -1.0}, "surf_weight"),
                      ({"surf_segments": 1}, "surf_segments"), ({"rime_alpha": 0.0}, "rime_alpha"),
                      ({"rime_beta_min": 4.0}, "rime_beta_min"),
                      ({"rime_warm_start_steps": -1}, "rime_warm_start_steps"),
                      ({"rime_warm_start_k": 0}, "rime_warm_start_k"),
                      ({"early_stopping_fraction": 1.0}, "early_stopping_fraction")):
        with pytest.raises(ConfigError, match=name):
            RewardServiceConfig(**bad)


def test_the_pool_hands_out_a_bounded_sample_of_distinct_segments():
    pool = SegmentPool(segment_length=4, capacity=50)
    rng = np.random.default_rng(0)
    from pbrl.bus.loadgen import make_chunk

    for episode in range(5):
        pool.add_chunk(make_chunk(40, rng, obs_dim=3, act_dim=1, episode=episode, first_step=0), "a")
    assert len(pool) == 50
    got = pool.sample_sids(20, rng)
    assert len(got) == 20 == len(np.unique(got)) and (np.diff(got) > 0).all()
    assert got.min() >= pool.oldest_sid and got.max() < pool.next_sid
    np.testing.assert_array_equal(pool.sample_sids(80, rng), pool.recent_sids())


# ---------------------------------------------------------------- through the service

@pytest.mark.timeout(120)
def test_the_service_warm_starts_its_first_fit_and_publishes_the_methods_figures(procs, router, run_id, tmp_path):
    from test_reward_service import Client, start_service

    client = Client(router, run_id)
    try:
        bus = client.bus
        metrics = bus.subscribe(bus.topics.metrics("reward-service"), S.Metrics, capacity=256)
        start_service(procs, router, run_id, tmp_path / "state", "acquisition_size=5", "surf=true",
                      "surf_segments=30", "rime=true", "rime_warm_start_steps=100", "norm_samples=2000",
                      "early_stopping_patience=5")
        client.feed(10)                                       # 10 episodes: 40 segments of 32 steps
        for _ in range(15):
            q = client.pull_wait()
            assert client.answer(q.query_id, query=q).accepted
        by_version: dict[int, dict] = {}
        deadline = time.monotonic() + 60
        while not by_version or max(by_version) < 2 or max(v["labels_trainable"] for v in by_version.values()) < 15:
            assert time.monotonic() < deadline, f"no second model on 15 labels: {sorted(by_version)}"
            got = metrics.get(timeout=1)
            if got is not None and got.msg.values["model_version"] >= 1:
                by_version[int(got.msg.values["model_version"])] = dict(got.msg.values)
    finally:
        client.close()
    first, last = by_version[1], by_version[max(by_version)]
    # the first fit started from the warm start (RIME's, on the pool's state entropy); later ones not
    assert np.isfinite(first["rime_warm_start_correlation"]) and first["rime_warm_start_correlation"] > 0.5
    assert np.isnan(last["rime_warm_start_correlation"])
    for v in (first, last):
        assert v["surf_unlabelled_pairs"] > 0 and 0 <= v["surf_pseudo_labels"] <= v["surf_unlabelled_pairs"]
        trained = v["rime_trusted"] + v["rime_flipped"] + v["rime_dropped"]
        assert 1 <= trained and trained + v["early_stopping_labels"] <= v["labels_trainable"]
        assert 1 <= v["train_best_epoch"] <= v["train_epochs"]
    assert last["rime_flipped"] == 0 or np.isfinite(last["rime_flips_right"])    # oracle labels, env returns known
