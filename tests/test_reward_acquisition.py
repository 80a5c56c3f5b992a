"""Acquisition functions on hand-made probabilities, against plain references written here, and the
50-duplicates sanity check."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from pbrl.bus import schema as S
from pbrl.config import ConfigError, from_dict
from pbrl.nets.reward import RewardEnsemble
from reward_service import acquisition as A
from reward_service.config import RewardServiceConfig
from reward_service.pool import SegmentPool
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


def test_entropy_and_disagreement_rank_the_pairs():
    h = A.entropy(P)
    assert h[0] == h[2] == h[3] == pytest.approx(np.log(2))
    assert h[0] > h[4] > h[1]  # entropy cannot tell ambiguity (0) from disagreement (2)
    d = A.disagreement(P)
    assert d[0] == 0 and d[1] == 0 and d[4] == 0
    assert np.argmax(d) == 2 and d[2] > d[3] > 0


def test_scores_of_confident_float32_members_are_finite():
    p = np.array([[1.0, 0.0, 1.0]], np.float32).repeat(3, 0)   # 1 - 1e-12 rounds to 1 in float32
    for name in A.SCORES:
        assert np.isfinite(A.SCORES[name](p)).all(), name


def test_variation_ratio_counts_the_members_votes():
    # the thesis's two cases: the members always predict the same class -> 0; every member says
    # 0.5 -> the binary maximum 1/2 (each member at exactly 0.5 gives half a vote to each side)
    v = A.variation_ratio(P)
    np.testing.assert_allclose(v, [0.5, 0.0, 0.5, 0.5, 0.0])   # agreeing at 0.7 is 0 as at 0.99
    votes = np.array([
        [0.9, 0.2, 0.51, 0.5],
        [0.8, 0.9, 0.51, 0.5],
        [0.6, 0.7, 0.51, 0.9],
        [0.3, 0.1, 0.49, 0.1],
        [0.5, 0.3, 0.49, 0.2],
    ])
    # votes for the modal answer, of 5: column 0 σ⁰ 3 + a half; 1: σ¹ 3; 2: σ⁰ 3, however slightly;
    # 3: σ¹ 2 + two halves
    np.testing.assert_allclose(A.variation_ratio(votes), [1 - 3.5 / 5, 1 - 3 / 5, 1 - 3 / 5, 1 - 3 / 5])
    np.testing.assert_allclose(A.variation_ratio(np.array([[0.2], [0.9], [0.7]])), [1 / 3])


def test_variation_ratio_selects_differently_from_entropy():
    # 0: the members agree at 0.6 (high entropy, no vote against); 1: three confident members
    # against one (p̄ 0.745: lower entropy, one vote in four against)
    p = np.array([[0.6, 0.99], [0.6, 0.99], [0.6, 0.99], [0.6, 0.01]])
    assert A.entropy(p)[0] > A.entropy(p)[1]
    np.testing.assert_allclose(A.variation_ratio(p), [0.0, 0.25])
    for seed in range(5):
        assert list(A.select("entropy", 1, np.random.default_rng(seed), p=p)[0]) == [0]
        assert list(A.select("variation_ratio", 1, np.random.default_rng(seed), p=p)[0]) == [1]


def test_variation_ratio_breaks_its_ties_by_entropy_not_by_position():
    # all but the last split two against one; the last agrees (highest entropy, no vote against)
    p = np.array([[0.9, 0.6, 0.99, 0.9, 0.51],
                  [0.9, 0.6, 0.99, 0.9, 0.51],
                  [0.1, 0.45, 0.2, 0.3, 0.51]])
    order = [1, 0, 3, 2, 4]   # by H(p̄): p̄ = 0.55, 0.633, 0.7, 0.727, then the agreeing one
    assert list(np.argsort(-A.entropy(p[:, :4]))) == order[:4]
    for seed in range(10):
        idx, scores = A.select("variation_ratio", 5, np.random.default_rng(seed), p=p)
        assert list(idx) == order
        np.testing.assert_allclose(scores, [1 / 3] * 4 + [0])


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


def _kcenter_reference(f, m, centers):
    """Farthest-first traversal, plainly: each pick the point farthest from the centers and the
    picks so far; without centers, the first is the point farthest from the origin."""
    picks = []
    for _ in range(m):
        taken = [f[i] for i in picks] + ([] if centers is None else list(centers))
        near = (np.linalg.norm(f[:, None] - np.array(taken)[None], axis=2).min(axis=1) if taken
                else np.linalg.norm(f, axis=1))
        picks.append(int(np.argmax(near)))
    return picks


# four clusters of ten candidates each; 0 and 1 have the members confident and one against the
# rest (high disagreement, p̄ ≈ 0.8), 2 and 3 every member near 0.5 (high entropy, no disagreement);
# each candidate a little different, so that no two scores tie
CLUSTER = np.repeat(np.arange(4), 10)
FEATURES = (np.array([[0, 0], [10, 0], [0, 10], [10, 10]], float)[CLUSTER]
            + 0.1 * np.random.default_rng(3).standard_normal((40, 2)))
_e = 0.001 * np.arange(40)
P4 = np.where(CLUSTER < 2, np.array([[0.99], [0.99], [0.99], [0.2]]) - np.array([[0], [0], [0], [1]]) * _e,
              0.5 + _e - 0.02)


@pytest.mark.parametrize("name, score, clusters", [("kcenter_disagreement", A.disagreement, (0, 1)),
                                                   ("kcenter_entropy", A.entropy, (2, 3))])
def test_kcenter_of_the_uncertain_covers_the_most_uncertain_half(name, score, clusters):
    s = score(P4)
    top = np.argsort(-s)[:20]
    assert set(CLUSTER[top]) == set(clusters)   # the most uncertain half is those two clusters
    assert len(set(CLUSTER[np.argsort(-s)[:2]])) == 1   # where top-2 by the score stays in one
    for m, centers in ((2, None), (3, None), (1, FEATURES[CLUSTER == clusters[0]][:1]),
                       (4, np.array([[5.0, 5.0]]))):
        idx, scores = A.select(name, m, np.random.default_rng(0), p=P4, features=FEATURES, centers=centers)
        assert list(idx) == list(top[_kcenter_reference(FEATURES[top], m, centers)]), (m, centers)
        np.testing.assert_allclose(scores, s[idx])
        assert set(CLUSTER[idx]) <= set(clusters)
        if m == 1:   # away from the labelled pair in the first of the two clusters
            assert CLUSTER[idx[0]] == clusters[1]
        else:        # spread out: both clusters
            assert set(CLUSTER[idx]) == set(clusters)
    assert len(set(CLUSTER[A.select("kcenter", 4, np.random.default_rng(0), features=FEATURES)[0]])) == 4


def _joint_mi(p, idx):
    """I(y_idx; member) by enumerating the 2^b label configurations of the pairs idx."""
    q = p[:, list(idx)]                                               # [K, b]
    configs = np.array(list(itertools.product([0, 1], repeat=q.shape[1])), bool)   # [2^b, b]
    joint = np.where(configs[None], q[:, None], 1 - q[:, None]).prod(axis=2).mean(axis=0)
    return -(joint * np.log(joint)).sum() + ((q * np.log(q) + (1 - q) * np.log(1 - q)).mean(axis=0)).sum()


def _members(seed, k, n):
    return 1 / (1 + np.exp(-3 * np.random.default_rng(seed).standard_normal((k, n))))


def test_batchbald_is_greedy_on_the_exact_joint_mutual_information():
    for seed in range(3):
        p = _members(seed, 4, 7)
        idx, gains = A.batchbald(p, 5, np.random.default_rng(seed))
        picks = []
        for _ in range(5):   # greedy by brute force
            rest = [n for n in range(7) if n not in picks]
            picks.append(rest[int(np.argmax([_joint_mi(p, picks + [n]) for n in rest]))])
        assert list(idx) == picks
        np.testing.assert_allclose(np.cumsum(gains), [_joint_mi(p, picks[:i + 1]) for i in range(5)], rtol=1e-9)
        assert gains.sum() <= np.log(4)   # a batch can tell at most which of the 4 members is right


def test_batchbald_of_one_pair_is_bald():
    for seed in range(5):
        p = _members(seed, 5, 30)
        idx, gains = A.select("batchbald", 1, np.random.default_rng(seed), p=p)
        assert list(idx) == [int(np.argmax(A.bald(p)))]
        assert gains[0] == pytest.approx(A.bald(p).max(), rel=1e-9)


def test_batchbald_past_its_exact_configurations_estimates_from_above_and_closely():
    p = _members(7, 4, 10)
    exact = _joint_mi(p, range(10))   # all ten, in whatever order, have this joint MI
    assert A.batchbald(p, 10, np.random.default_rng(0))[1].sum() == pytest.approx(exact, rel=1e-9)
    for most in (16, 64):   # exact for 5 and 7 pairs, merged past that
        merged = A.batchbald(p, 10, np.random.default_rng(0), max_configs=most)[1].sum()
        assert exact - 1e-9 <= merged <= exact + 0.05, (most, merged, exact)


def test_batchbald_asks_about_fifty_copies_of_a_pair_at_most_once_top_k_bald_many_times():
    # six members: with fewer, a batch of 10 nears the log K bound and a second copy's little
    # (labels are noisy draws at 0.99, so a second one tells a little more) can come out on top
    for seed in range(3):
        rng = np.random.default_rng(seed)
        others = _members(seed, 6, 50) * 0.8 + 0.1            # 50 pairs, BALD below the copies'
        copy = np.array([[0.99]] * 3 + [[0.01]] * 3)           # confident disagreement: BALD ~0.64
        p = np.concatenate([others, copy.repeat(50, axis=1)], axis=1)
        bald_idx, _ = A.select("bald", 10, rng, p=p)
        assert (bald_idx >= 50).sum() == 10
        idx, gains = A.select("batchbald", 10, rng, p=p)
        assert (idx >= 50).sum() == 1 and idx[0] >= 50 and len(set(idx)) == 10
        assert gains.sum() == pytest.approx(_joint_mi(p, idx), rel=1e-9)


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
    for name in A.names():
        assert RewardServiceConfig(acquisition=name).acquisition == name


def test_choose_scores_candidates_with_the_model_and_falls_back_to_uniform_without_one():
    pool = _Pool(10)
    chosen = _choose("disagreement", pool)
    assert chosen.name == "disagreement" and len(chosen.left) == 5
    assert (chosen.left == 0).all() and (chosen.scores > 0.4).all() and (chosen.left != chosen.right).all()
    blind = _choose("disagreement", pool, pair_probs=None)
    assert blind.name == "uniform" and not (blind.left == 0).all() and (blind.scores == 0).all()
    assert pool.episodes == [0, 0]


def test_choose_the_combined_ones_and_batchbald_with_a_model_and_their_fallbacks_without():
    features = np.arange(10.0)[:, None]

    def by_segment(sids):
        return features[sids]

    for name in ("kcenter_disagreement", "kcenter_entropy"):
        chosen = _choose(name, _Pool(10), segment_features=by_segment, labelled_pairs=lambda limit: None)
        assert chosen.name == name and len(chosen.left) == 5
        score = {"kcenter_disagreement": A.disagreement, "kcenter_entropy": A.entropy}[name]
        np.testing.assert_allclose(chosen.scores, score(_disagree_about_segment_0(chosen.left, chosen.right)))
        blind = _choose(name, _Pool(10), pair_probs=None, segment_features=by_segment,
                        labelled_pairs=lambda limit: None)
        assert blind.name == "kcenter" and (blind.scores == 0).all()
    chosen = _choose("batchbald", _Pool(10))
    assert chosen.name == "batchbald" and len(chosen.left) == 5 and chosen.left[0] == 0
    assert chosen.scores[0] == pytest.approx(np.log(2) - A.binary_entropy(np.array(0.99)))
    assert (np.diff(chosen.scores) <= 1e-12).all()   # each gain at most the one before
    assert _choose("batchbald", _Pool(10), pair_probs=None).name == "uniform"


def test_a_registered_selector_gets_what_it_uses_and_its_fallback_runs_without_a_model(monkeypatch):
    monkeypatch.setattr(A, "ACQUISITIONS", dict(A.ACQUISITIONS))   # registrations end with the test
    monkeypatch.setattr(A, "SCORES", dict(A.SCORES))
    seen = []

    @A.register("farthest_left", uses_features=True, without_model="kcenter")
    def farthest_left(candidates, m, rng):   # the m candidates of the largest first feature
        seen.append(candidates)
        idx = np.argsort(-candidates.features[:, 0], kind="stable")[:m]
        return idx, candidates.features[idx, 0]

    features = np.arange(10.0)[:, None]
    chosen = _choose("farthest_left", _Pool(10), segment_features=lambda sids: features[sids],
                     labelled_pairs=lambda limit: None, m=2)
    (got,) = seen
    assert got.count == 40 and got.p.shape == (4, 40) and got.features.shape == (40, 2) and got.centers is None
    assert chosen.name == "farthest_left" and list(chosen.left) == [9, 9]
    blind = _choose("farthest_left", _Pool(10), pair_probs=None, segment_features=lambda sids: features[sids],
                    labelled_pairs=lambda limit: None, m=2)
    assert blind.name == "kcenter" and len(seen) == 1
    assert "farthest_left" in A.names() and RewardServiceConfig(acquisition="farthest_left")

    A.register_score("least_sure", tiebreak=A.entropy)(lambda p: -A.disagreement(p))
    for seed in range(5):   # 0, 1 and 4 tie at no disagreement; by H(p̄): 0 (p̄ 0.5), then 4 (0.7), then 1
        np.testing.assert_array_equal(A.select("least_sure", 2, np.random.default_rng(seed), p=P)[0], [0, 4])
    with pytest.raises(ValueError, match="'bald' is already registered"):
        A.register_score("bald")(A.bald)
    with pytest.raises(ValueError, match="without_model='bald' must name a registered acquisition function "
                                         "that does not use the model"):
        A.register("needs_a_fallback", without_model="bald")(farthest_left)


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


def _copied_pair(rng):
    """60 random segments, their true returns, the pair to copy and 8 labelled pairs of the others."""
    w = np.array([1.0, -0.5, 0.25])
    segs = rng.standard_normal((60, H, OBS + ACT)).astype(np.float32)
    # the copied pair: equal true returns, actions far outside the labelled data, where the members
    # extrapolate apart (confident disagreement) until one label of it is in
    segs[1] = segs[0]
    segs[1, :, OBS:] += 4
    ret = (segs[..., :OBS] @ w).sum(-1)
    labelled = [tuple(rng.choice(np.arange(2, 60), 2, replace=False)) for _ in range(8)]
    return segs, ret, (0, 1), labelled


def _active_loop(name: str, rounds: int = 12) -> int:
    """Acquisition size 1 with a refit after every label; the candidates are 10 random pairs plus
    50 copies of one pair. Returns how often the copied pair was acquired."""
    rng = np.random.default_rng(0)
    segs, ret, dup, labelled = _copied_pair(rng)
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


def test_batchbald_of_a_fitted_ensemble_asks_about_fifty_copies_once_top_k_bald_many_times():
    rng = np.random.default_rng(3)   # a draw where the copied pair is the members' most disputed
    segs, ret, dup, labelled = _copied_pair(rng)
    li, ri = np.array(labelled).T
    y = np.where(ret[li] == ret[ri], 0.5, ret[li] > ret[ri]).astype(np.float32)
    cfg = RewardServiceConfig(hidden_sizes=[16], epochs=40, lr=1e-2, bootstrap=False, heldout_fraction=0.0)
    model = fit(RewardEnsemble(OBS, ACT, 5, [16]), PairData(segs[li], segs[ri], y, np.zeros(len(li), bool)), cfg,
                np.random.default_rng(1)).model
    cand = [tuple(rng.choice(np.arange(2, 60), 2, replace=False)) for _ in range(50)] + [dup] * 50
    cl, cr = np.array(cand).T
    p = _pair_probs(model, segs[cl], segs[cr])
    assert (A.select("bald", 10, np.random.default_rng(0), p=p)[0] >= 50).sum() >= 5
    idx, _ = A.select("batchbald", 10, np.random.default_rng(0), p=p)
    assert (idx >= 50).sum() == 1 and len(set(idx)) == 10


@pytest.mark.timeout(120)
def test_bald_asks_about_fifty_copies_of_a_pair_at_most_once_uniform_repeatedly():
    assert _active_loop("bald") == 1  # at most once; this pair is worth asking about once
    assert _active_loop("uniform") >= 5


# ---------------------------------------------------------------------- Repeated CartPole


def _segment_pool(episodes: int = 20, steps: int = 25, h: int = 5, capacity: int = 1000, pool=None, first: int = 0):
    """A real pool (or ``pool``, extended) with episodes first.. of ``steps`` steps cut into
    segments of ``h``; obs [episode, step] identify each step."""
    pool = SegmentPool(h, capacity) if pool is None else pool
    for e in range(first, first + episodes):
        c = S.TrajectoryChunk(env_id="Toy-v0")
        S.pack(np.stack([np.full(steps, e), np.arange(steps)], 1).astype(np.float32), c.obs)
        S.pack(np.zeros((steps, 1), np.float32), c.action)
        S.pack(np.zeros(steps, np.float32), c.env_reward)
        S.pack(np.arange(steps) == steps - 1, c.terminated)
        S.pack(np.zeros(steps, bool), c.truncated)
        S.pack(np.full(steps, e, np.int64), c.episode_id)
        S.pack(np.arange(steps, dtype=np.int64), c.episode_step)
        pool.add_chunk(c, "actor-0")
    return pool


def _choose_repeated(name, pool, rng, repeated, pair_probs=None, m=10, oversampling=5):
    chosen = A.choose(name, m, pool, rng, oversampling=oversampling, recent_episodes=3, pair_probs=pair_probs,
                      segment_features=_no_features, labelled_pairs=_no_features, repeated=repeated)
    repeated.count(chosen.left, chosen.right)
    return chosen


def _first_candidate(pool, rng_seed, m=10, oversampling=5):
    """The documented fixed pair: the first candidate the first acquisition draws."""
    left, right = pool.draw_pairs(m * oversampling, np.random.default_rng(rng_seed))
    return int(left[0]), int(right[0])


def test_repeat_pair_is_validated_by_name():
    assert RewardServiceConfig().repeat_pair == 0 and RewardServiceConfig(repeat_pair=50).repeat_pair == 50
    for bad in (-1, True, 2.5, "50", 10**6):
        with pytest.raises(ConfigError, match=r"repeat_pair must be a whole number in \[0, 100000\]"):
            RewardServiceConfig(repeat_pair=bad)
    cfg = from_dict(RewardServiceConfig, {"repeat_pair": "30"}, "reward_service")   # --set gives text
    assert cfg.repeat_pair == 30


def test_uniform_asks_the_repeated_pair_in_proportion_to_its_copies():
    pool = _segment_pool()                  # 100 segments
    n_seg, copies, m, oversampling, rounds = len(pool), 30, 10, 5, 400
    cands = m * oversampling
    rep = A.RepeatedPair(copies)
    rng = np.random.default_rng(0)
    for _ in range(rounds):
        chosen = _choose_repeated("uniform", pool, rng, rep, m=m, oversampling=oversampling)
        assert len(chosen.left) == m
    assert (rep.left, rep.right) == _first_candidate(pool, 0) and rep.pairs == 1
    # m of the cands + copies candidates are taken uniformly without replacement (hypergeometric);
    # an ordinary candidate is the pair (either order) with chance q; the first round also has the
    # drawn original among its candidates
    q = 2 / (n_seg * (n_seg - 1))
    total = cands + copies
    p = (copies + cands * q) / total
    first = (copies + 1 + (cands - 1) * q) / total
    expected = m * (first + (rounds - 1) * p)
    var = rounds * m * p * (1 - p) * (total - m) / (total - 1)
    assert abs(rep.asked - expected) < 5 * np.sqrt(var), (rep.asked, expected, np.sqrt(var))
    assert rep.queries == rounds * m
    assert rep.metrics()["repeat_pair/fraction"] == pytest.approx(copies / total, abs=0.04)
    assert rep.asked_again == rep.asked - 1


def test_disagreement_counts_the_repeated_pair_exactly_while_the_model_disputes_it():
    pool = _segment_pool()
    pair = _first_candidate(pool, 7, m=4)
    is_pair = lambda l, r: ((l == pair[0]) & (r == pair[1])) | ((l == pair[1]) & (r == pair[0]))  # noqa: E731

    def disputed(left, right):   # confident 2 against 2 on the pair (std 0.49), mild elsewhere (0.1)
        d = np.where(is_pair(left, right), 0.49, 0.1)
        return 0.5 + np.stack([d, d, -d, -d])

    def settled(left, right):    # every member sure of the pair, mild disagreement elsewhere
        d = np.where(is_pair(left, right), 0.0, 0.1)
        return np.where(is_pair(left, right), 0.99, 0.5 + np.stack([d, d, -d, -d]))

    rep = A.RepeatedPair(30)
    rng = np.random.default_rng(7)
    for _ in range(3):
        chosen = _choose_repeated("disagreement", pool, rng, rep, pair_probs=disputed, m=4)
        assert is_pair(chosen.left, chosen.right).all()   # all four of the top scores are copies
    assert (rep.left, rep.right) == pair
    assert (rep.asked, rep.asked_again, rep.queries) == (12, 11, 12)
    for _ in range(2):
        chosen = _choose_repeated("disagreement", pool, rng, rep, pair_probs=settled, m=4)
        assert not is_pair(chosen.left, chosen.right).any()
    metrics = rep.metrics()
    counts = [metrics[f"repeat_pair/{k}"] for k in ("asked", "asked_again", "queries")]
    assert counts == [12, 11, 20]
    assert metrics["repeat_pair/fraction"] == pytest.approx(12 / 20)
    assert metrics["repeat_pair/pairs"] == 1 and metrics["repeat_pair/copies"] == 30


def test_a_repeated_pair_that_left_the_pool_is_replaced_and_counted_afresh():
    import copy

    pool = _segment_pool(episodes=4, capacity=20)
    rep = A.RepeatedPair(30)

    def disputed(left, right):   # whatever the pair is now: the model disputes it
        d = np.where(((left == rep.left) & (right == rep.right)), 0.49, 0.1)
        return 0.5 + np.stack([d, d, -d, -d])

    rng = np.random.default_rng(1)
    _choose_repeated("disagreement", pool, rng, rep, pair_probs=disputed, m=4)
    old = (rep.left, rep.right)
    assert (rep.asked, rep.asked_again) == (4, 3)
    _segment_pool(episodes=4, capacity=20, pool=pool, first=4)   # 20 new segments fill the ring
    assert pool.oldest_sid > max(old)
    first = pool.draw_pairs(4 * 5, copy.deepcopy(rng))
    _choose_repeated("disagreement", pool, rng, rep, pair_probs=disputed, m=4)
    assert (rep.left, rep.right) == (int(first[0][0]), int(first[1][0])) and rep.pairs == 2
    assert (rep.asked, rep.asked_again, rep.queries) == (8, 6, 8)


def test_the_reward_service_reports_how_often_its_queries_asked_the_repeated_pair(tmp_path, run_id):
    from pbrl.bus.session import Bus
    from pbrl.config import BusConfig
    from pbrl.bus.ports import free_port
    from reward_service.service import RewardService
    from reward_service.store import StateStore

    cfg = RewardServiceConfig(repeat_pair=40, acquisition="uniform", acquisition_size=5, oversampling=2,
                              segment_length=5, seed=3)
    store = StateStore(tmp_path / "state")
    bus = Bus(BusConfig(mode="peer", connect=[], listen=[f"tcp/127.0.0.1:{free_port()}"]), run_id,
              role="reward-service", process_id="reward")
    try:
        service = RewardService(cfg, bus, store)
        _segment_pool(pool=service.pool)
        pair = _first_candidate(service.pool, cfg.seed, m=5, oversampling=2)
        key = {(int(service.pool.segment(s).episode_id), int(service.pool.segment(s).start_step)) for s in pair}
        issued = [q for _ in range(20) for q in service.acquire(5)]
        asked = sum({(q.left.episode_id, q.left.start_step), (q.right.episode_id, q.right.start_step)} == key
                    for q in issued)
        service.publish_metrics()   # what it publishes is metric_values()
        values = service.metric_values()
        assert values["repeat_pair/asked"] == asked > 0 and values["repeat_pair/queries"] == len(issued) == 100
        assert values["repeat_pair/asked_again"] == asked - 1
        assert values["repeat_pair/fraction"] == pytest.approx(asked / 100)
        off = RewardService(RewardServiceConfig(), bus, StateStore(tmp_path / "off"))
        assert not any(k.startswith("repeat_pair/") for k in off.metric_values())
        off.store.close()
    finally:
        bus.close()
        store.close()
