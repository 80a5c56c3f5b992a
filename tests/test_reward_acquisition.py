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
