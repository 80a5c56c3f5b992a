"""Acquisition functions on hand-made probabilities, and the 50-duplicates sanity check."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pbrl.reward_nets import RewardEnsemble
from reward_service import acquisition as A
from reward_service.config import RewardServiceConfig
from reward_service.training import PairData, fit, preference_logits

torch.set_num_threads(1)

# columns: 0 every member unsure, 1 every member confident and agreeing, 2 confident and
# disagreeing (two against two), 3 mildly disagreeing, 4 agreeing at 0.7
P = np.array([
    [0.5, 0.99, 0.99, 0.6, 0.7],
    [0.5, 0.99, 0.99, 0.4, 0.7],
    [0.5, 0.99, 0.01, 0.6, 0.7],
    [0.5, 0.99, 0.01, 0.4, 0.7],
])


def test_bald_is_zero_when_all_say_half_and_highest_for_confident_disagreement():
    b = A.bald(P)
    assert b[0] == pytest.approx(0.0, abs=1e-9)
    assert b[4] == pytest.approx(0.0, abs=1e-9)
    assert np.argmax(b) == 2
    assert b[2] > b[3] > b[1] >= 0
    assert b[2] == pytest.approx(np.log(2) - A.binary_entropy(np.array(0.99)), rel=1e-6)


def test_entropy_disagreement_and_variation_ratio_rank_the_pairs():
    h = A.entropy(P)
    assert h[0] == h[2] == h[3] == pytest.approx(np.log(2))
    assert h[0] > h[4] > h[1]  # entropy cannot tell ambiguity (0) from disagreement (2)
    d = A.disagreement(P)
    assert d[0] == 0 and d[1] == 0 and d[4] == 0
    assert np.argmax(d) == 2 and d[2] > d[3] > 0
    v = A.variation_ratio(P)
    np.testing.assert_allclose(v, [0.5, 0.01, 0.5, 0.5, 0.3])


def test_select_takes_the_top_scores_and_breaks_ties_at_random():
    rng = np.random.default_rng(0)
    idx, scores = A.select("bald", 2, rng, p=P)
    assert list(idx) == [2, 3] and scores[0] > scores[1]
    firsts = {int(A.select("entropy", 1, np.random.default_rng(s), p=P)[0][0]) for s in range(20)}
    assert firsts == {0, 2, 3}  # the three pairs whose mean is 0.5, each sometimes
    with pytest.raises(ValueError, match="unknown acquisition function 'nope'"):
        A.select("nope", 1, rng, p=P)


def test_uniform_picks_distinct_candidates_whatever_the_model_says():
    picks = np.zeros(5)
    for seed in range(200):
        idx, _ = A.select("uniform", 2, np.random.default_rng(seed), p=P)
        assert len(set(idx)) == 2
        picks[idx] += 1
    assert picks.min() > 50  # every candidate, about 80 times each


def test_kcenter_covers_clusters_and_skips_ones_already_labelled():
    rng = np.random.default_rng(1)
    centres = np.array([[0, 0], [10, 0], [0, 10]], np.float32)
    points = np.concatenate([c + 0.1 * rng.standard_normal((20, 2)) for c in centres]).astype(np.float32)
    cluster = np.repeat(np.arange(3), 20)
    picked = A.kcenter_greedy(points, 3)
    assert sorted(cluster[picked]) == [0, 1, 2]
    picked = A.kcenter_greedy(points, 2, centers=np.array([[10, 0]], np.float32))
    assert sorted(cluster[picked]) == [0, 2]


class _Pool:
    """``draw_pairs`` of a pool of segments 0..size-1; records the episodes each draw asked for."""

    def __init__(self, size: int):
        self.size = size
        self.episodes: list[int] = []

    def draw_pairs(self, n, rng, episodes=0):
        self.episodes.append(episodes)
        if self.size < 2:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        left = rng.integers(0, self.size, n)
        return left, (left + rng.integers(1, self.size, n)) % self.size


def _disagree_about_segment_0(left, right):
    """Four members, confident and split two against two on pairs with segment 0 on the left."""
    split = np.where(left == 0, 0.49, 0.0)
    return 0.5 + np.stack([split, split, -split, -split])


def _no_features(_):
    raise AssertionError("only kcenter asks for features")


def _choose(name, pool, pair_probs=_disagree_about_segment_0, segment_features=_no_features,
            labelled_pairs=_no_features, m=5):
    return A.choose(name, m, pool, np.random.default_rng(0), oversampling=20, recent_episodes=3,
                    pair_probs=pair_probs, segment_features=segment_features, labelled_pairs=labelled_pairs)


def test_every_acquisition_name_is_a_valid_setting():
    for name in A.NAMES:
        assert RewardServiceConfig(acquisition=name).acquisition == name


def test_choose_scores_candidates_with_the_model_and_falls_back_to_uniform_without_one():
    pool = _Pool(10)
    chosen = _choose("disagreement", pool)
    assert chosen.name == "disagreement" and len(chosen.left) == 5
    assert (chosen.left == 0).all() and (chosen.scores > 0.4).all() and (chosen.left != chosen.right).all()
    blind = _choose("disagreement", pool, pair_probs=None)
    assert blind.name == "uniform" and not (blind.left == 0).all() and (blind.scores == 0).all()
    assert pool.episodes == [0, 0]


def test_choose_draws_near_on_policy_candidates_from_the_last_episodes():
    pool = _Pool(10)
    assert _choose("near_on_policy", pool, pair_probs=None).name == "near_on_policy"
    assert pool.episodes == [3]
    assert _choose("near_on_policy", _Pool(1)) is None  # fewer than two segments there


def test_choose_kcenter_covers_the_candidates_features_away_from_the_labelled_pairs():
    features = np.array([[0.0], [0.0], [10.0], [10.0]])   # segment -> one feature; 0, 1 alike
    asked = []

    def labelled(limit):
        asked.append(limit)
        return np.array([[0.0, 0.0]])   # a labelled pair of two segments like 0 and 1

    chosen = _choose("kcenter", _Pool(4), pair_probs=None, segment_features=lambda sids: features[sids],
                     labelled_pairs=labelled, m=1)
    assert chosen.name == "kcenter" and asked == [A.KCENTER_LABELLED_PAIRS]
    assert features[chosen.left[0], 0] == 10 and features[chosen.right[0], 0] == 10


OBS, ACT, H = 3, 1, 10


def _pair_probs(model, left, right):
    with torch.no_grad():
        return torch.sigmoid(preference_logits(model, torch.from_numpy(left), torch.from_numpy(right))).numpy()


def _active_loop(name: str, rounds: int = 12) -> int:
    """Acquisition size 1 with a refit after every label; the candidates are 10 random pairs plus
    50 copies of one pair. Returns how often the copied pair was acquired."""
    rng = np.random.default_rng(0)
    w = np.array([1.0, -0.5, 0.25])
    segs = rng.standard_normal((60, H, OBS + ACT)).astype(np.float32)
    # the copied pair: equal true returns, actions far outside the labelled data, where the members
    # extrapolate apart (confident disagreement) until one label of it is in
    segs[1] = segs[0]
    segs[1, :, OBS:] += 4
    ret = (segs[..., :OBS] @ w).sum(-1)
    dup = (0, 1)
    labelled = [tuple(rng.choice(np.arange(2, 60), 2, replace=False)) for _ in range(8)]
    cfg = RewardServiceConfig(hidden_sizes=[16], epochs=40, lr=1e-2, bootstrap=False, heldout_fraction=0.0)
    model = RewardEnsemble(OBS, ACT, 5, [16])
    fit_rng = np.random.default_rng(1)
    hits = 0
    for _ in range(rounds):
        li, ri = np.array(labelled).T
        y = np.where(ret[li] == ret[ri], 0.5, ret[li] > ret[ri]).astype(np.float32)
        data = PairData(segs[li], segs[ri], y, np.zeros(len(li), bool))
        model = fit(model, data, cfg, fit_rng).model
        cand = [tuple(rng.choice(np.arange(2, 60), 2, replace=False)) for _ in range(10)] + [dup] * 50
        cl, cr = np.array(cand).T
        idx, _ = A.select(name, 1, rng, p=_pair_probs(model, segs[cl], segs[cr]), n=len(cand))
        chosen = cand[int(idx[0])]
        hits += chosen == dup
        labelled.append(chosen)
    return hits


@pytest.mark.timeout(120)
def test_bald_asks_about_fifty_copies_of_a_pair_at_most_once_uniform_repeatedly():
    assert _active_loop("bald") == 1  # at most once; this pair is worth asking about once
    assert _active_loop("uniform") >= 5
