"""Each scripted teacher's answers over many synthetic segment pairs match its definition."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pbrl.config import ConfigError, from_dict
from pbrl.bus.schema import Choice, PreferenceQuery, pack

from labeler.teachers import LabelerConfig, Teacher, choose, key_rng, segment_return

H = 20
N = 4000
pytestmark = pytest.mark.timeout(60)


def pairs(n: int = N, seed: int = 1, scale: float = 1.0):
    rng = np.random.default_rng(seed)
    return rng.normal(0, scale, (n, H)), rng.normal(0, scale, (n, H))


def labels(cfg: LabelerConfig, r0, r1) -> np.ndarray:
    return np.array([choose(cfg, a, b, key_rng(cfg.seed, str(i))) for i, (a, b) in enumerate(zip(r0, r1))])


def oracle(r0, r1) -> np.ndarray:
    R0, R1 = r0.sum(1), r1.sum(1)
    return np.where(R0 > R1, Choice.LEFT, np.where(R0 < R1, Choice.RIGHT, Choice.EQUAL))


def binomial_tolerance(p: float, n: int) -> float:
    return 4 * math.sqrt(p * (1 - p) / n)  # 4 standard errors: a false failure ~1 in 16000


def test_oracle_prefers_the_higher_return_and_ties_are_equal():
    r0, r1 = pairs()
    np.testing.assert_array_equal(labels(LabelerConfig(teacher="oracle"), r0, r1), oracle(r0, r1))
    same = np.ones(H)
    assert choose(LabelerConfig(), same, same.copy(), key_rng(0, "t")) == Choice.EQUAL


def test_mistake_flips_about_epsilon_of_the_oracle_labels():
    r0, r1 = pairs()
    for eps in (0.1, 0.3):
        got = labels(LabelerConfig(teacher="mistake", epsilon=eps), r0, r1)
        truth = oracle(r0, r1)
        assert set(np.unique(got)) <= {Choice.LEFT, Choice.RIGHT}
        flipped = np.mean(got != truth)
        assert abs(flipped - eps) < binomial_tolerance(eps, N), (eps, flipped)


def test_stochastic_follows_the_sigmoid_of_the_return_difference():
    beta = 0.5
    cfg = LabelerConfig(teacher="stochastic", beta=beta)
    rng = np.random.default_rng(2)
    # returns differing by fixed amounts d: P[LEFT] must be sigmoid(beta * d) at each d
    for d in (-4.0, -1.0, 0.0, 1.0, 3.0):
        n = 3000
        base = rng.normal(0, 1, (n, H))
        r1 = base
        r0 = base + d / H
        got = np.array([choose(cfg, a, b, key_rng(5, f"{d}-{i}")) for i, (a, b) in enumerate(zip(r0, r1))])
        p = 1 / (1 + math.exp(-beta * d))
        assert set(np.unique(got)) <= {Choice.LEFT, Choice.RIGHT}
        assert abs(np.mean(got == Choice.LEFT) - p) < binomial_tolerance(p, n), (d, p)


def test_myopic_weights_later_steps_more():
    gamma = 0.9
    cfg = LabelerConfig(teacher="myopic", gamma=gamma)
    early, late = np.zeros(H), np.zeros(H)
    early[0], late[-1] = 5.0, 1.0   # the early reward is bigger, but it is γ^(H-1) ≈ 0.135 away
    assert early.sum() > late.sum()
    assert choose(LabelerConfig(teacher="oracle"), early, late, key_rng(0, "a")) == Choice.LEFT
    assert choose(cfg, early, late, key_rng(0, "a")) == Choice.RIGHT
    assert segment_return(late, gamma) == pytest.approx(1.0)
    assert segment_return(early, gamma) == pytest.approx(5.0 * gamma ** (H - 1))
    # over random pairs: exactly the oracle on discounted returns
    r0, r1 = pairs()
    w = gamma ** np.arange(H - 1, -1, -1)
    d0, d1 = r0 @ w, r1 @ w
    expected = np.where(d0 > d1, Choice.LEFT, Choice.RIGHT)
    np.testing.assert_array_equal(labels(cfg, r0, r1), expected)
    assert np.mean(expected != oracle(r0, r1)) > 0.1  # and it does disagree with the oracle


def test_equal_threshold_answers_equal_for_close_returns():
    r0, r1 = pairs()
    threshold = 2.0
    got = labels(LabelerConfig(teacher="equal", equal_threshold=threshold), r0, r1)
    close = np.abs(r0.sum(1) - r1.sum(1)) < threshold
    assert 0.2 < close.mean() < 0.8
    assert np.all(got[close] == Choice.EQUAL)
    np.testing.assert_array_equal(got[~close], oracle(r0, r1)[~close])
    from pbrl.bus.schema import label_value

    assert label_value(Choice.EQUAL) == 0.5


def test_skip_declines_when_both_returns_are_below_the_threshold():
    r0, r1 = pairs()
    threshold = 1.0
    got = labels(LabelerConfig(teacher="skip", skip_threshold=threshold), r0, r1)
    both_low = np.maximum(r0.sum(1), r1.sum(1)) < threshold
    assert 0.2 < both_low.mean() < 0.8
    assert np.all(got[both_low] == Choice.SKIP)
    np.testing.assert_array_equal(got[~both_low], oracle(r0, r1)[~both_low])


def test_a_teacher_is_a_seeded_function_of_the_query():
    r0, r1 = pairs(200)
    a = labels(LabelerConfig(teacher="stochastic", seed=3), r0, r1)
    b = labels(LabelerConfig(teacher="stochastic", seed=3), r0, r1)
    c = labels(LabelerConfig(teacher="stochastic", seed=4), r0, r1)
    np.testing.assert_array_equal(a, b)
    assert np.any(a != c)


def _query(env_id: str, left: dict, right: dict) -> PreferenceQuery:
    q = PreferenceQuery(query_id="q-1", env_id=env_id)
    for seg, arrays in ((q.left, left), (q.right, right)):
        for name, value in arrays.items():
            pack(np.asarray(value), getattr(seg, name))
    return q


def test_failure_label_reward_for_cartpole():
    """CartPole pays +1 per step; with label_reward failure the segment that ends in a fall loses.

    The failing segment's last state is about to leave the track (x = 2.39, moving right): the
    teacher replays that step in CartPole and sees it terminate."""
    h = 5
    ok_obs = np.zeros((h, 4), np.float32)
    fall_obs = np.zeros((h, 4), np.float32)
    fall_obs[-1] = [2.39, 1.0, 0.0, 0.0]
    ones = np.ones(h, np.float32)
    act = np.ones(h, np.int64)
    q = _query("CartPole-v1", {"obs": ok_obs, "action": act, "env_reward": ones},
               {"obs": fall_obs, "action": act, "env_reward": ones})
    assert Teacher(LabelerConfig(teacher="oracle")).label(q) == Choice.EQUAL  # env reward: a tie
    teacher = Teacher(LabelerConfig(teacher="oracle", label_reward="failure"))
    np.testing.assert_array_equal(teacher.rewards(q.env_id, q.right), [0, 0, 0, 0, -1])
    assert teacher.label(q) == Choice.LEFT
    teacher.close()


@pytest.mark.parametrize("values, match", [
    ({"teacher": "grumpy"}, "labeler.teacher 'grumpy' is not one of oracle"),
    ({"teacher": "equal"}, "equal_threshold must be set > 0"),
    ({"teacher": "skip"}, "skip_threshold must be set for the skip teacher"),
    ({"epsilon": 1.5}, "epsilon must be a probability"),
    ({"beta": 0}, "beta must be > 0"),
    ({"gamma": "x"}, "labeler.gamma must be a number"),
    ({"skip_threshold": "low"}, "skip_threshold must be a number"),
    ({"label_reward": "sparse"}, "label_reward 'sparse' is not one of env, failure"),
    ({"colour": 1}, "unknown key"),
])
def test_bad_config_is_a_clear_error(values, match):
    with pytest.raises(ConfigError, match=match):
        from_dict(LabelerConfig, values, "labeler")
