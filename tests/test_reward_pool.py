"""Cutting trajectory chunks into segments that never cross an episode boundary."""

from __future__ import annotations

import numpy as np
import pytest

from pbrl import schema as S
from reward_service.pool import PoolError, SegmentPool


def chunk(episode_id, episode_step, done_at=(), obs_dim=2, env_id="Toy-v0", env_index=0):
    """A chunk whose obs[t, 0] is the episode id and obs[t, 1] the episode step (easy to check)."""
    episode_id = np.asarray(episode_id, np.int64)
    episode_step = np.asarray(episode_step, np.int64)
    T = len(episode_id)
    obs = np.stack([episode_id, episode_step] + [np.zeros(T)] * (obs_dim - 2), axis=1).astype(np.float32)
    terminated = np.zeros(T, bool)
    terminated[list(done_at)] = True
    c = S.TrajectoryChunk(env_id=env_id, env_index=env_index)
    S.pack(obs, c.obs)
    S.pack(np.zeros((T, 1), np.float32), c.action)
    S.pack(episode_step.astype(np.float32), c.env_reward)
    S.pack(terminated, c.terminated)
    S.pack(np.zeros(T, bool), c.truncated)
    S.pack(episode_id, c.episode_id)
    S.pack(episode_step, c.episode_step)
    S.pack(np.zeros((T, 3)), c.qpos)
    S.pack(np.zeros((T, 3)), c.qvel)
    S.pack(episode_step * 0.01, c.sim_time)
    return c


def episodes_of(pool):
    sids = pool.recent_sids()
    obs = pool.arrays(sids, "obs")
    return obs[:, :, 0], obs[:, :, 1]


def test_episode_spanning_chunks_and_a_chunk_holding_two_episodes():
    pool = SegmentPool(segment_length=10, capacity=100)
    # episode 0: steps 0..24 over two chunks, ends inside the second; episode 1 starts there
    pool.add_chunk(chunk([0] * 16, range(16)), "a0")
    pool.add_chunk(chunk([0] * 9 + [1] * 7, list(range(16, 25)) + list(range(7)), done_at=[8]), "a0")
    pool.add_chunk(chunk([1] * 16, range(7, 23)), "a0")
    ep, step = episodes_of(pool)
    assert (ep == ep[:, :1]).all(), "a segment crossed an episode boundary"
    assert [int(s[0]) for s in step] == [0, 10, 0, 10]
    assert (np.diff(step, axis=1) == 1).all()
    assert pool.stats["steps_dropped_short"] == 5  # episode 0's steps 20..24
    seg = pool.segment(int(pool.recent_sids()[2]))
    assert (seg.episode_id, seg.start_step, seg.source_id) == (1, 0, "a0")
    assert S.unpack(seg.qpos).shape == (10, 3) and S.unpack(seg.sim_time)[0] == 0.0


def test_short_tails_are_padded_explicitly_when_asked():
    pool = SegmentPool(segment_length=10, capacity=100, short_tail="pad")
    pool.add_chunk(chunk([3] * 14, range(14), done_at=[13]), "a0")
    _, step = episodes_of(pool)
    assert step[1].tolist() == [10, 11, 12, 13] + [13] * 6
    assert pool.stats["segments_padded"] == 1 and pool.stats["steps_dropped_short"] == 0


def test_a_stream_that_does_not_continue_loses_its_unfinished_steps_not_its_boundaries():
    pool = SegmentPool(segment_length=10, capacity=100)
    pool.add_chunk(chunk([0] * 6, range(6)), "a0")
    pool.add_chunk(chunk([0] * 6, range(8, 14)), "a0")   # steps 6, 7 never arrived
    pool.add_chunk(chunk([0] * 6, range(14, 20)), "a0")
    pool.add_chunk(chunk([5] * 6, range(6)), "a1")       # another actor: its own stream
    pool.add_chunk(chunk([5] * 6, range(6, 12)), "a1", incarnation=7)  # restarted: new stream
    assert pool.stats["steps_dropped_gap"] == 6 + 6
    _, step = episodes_of(pool)
    assert step.tolist() == [list(range(8, 18))]


def test_the_pool_keeps_the_most_recent_segments_and_recent_episodes():
    pool = SegmentPool(segment_length=5, capacity=4)
    for e in range(6):
        pool.add_chunk(chunk([e] * 10, range(10), done_at=[9]), "a0")
    assert len(pool) == 4
    ep, _ = episodes_of(pool)
    assert ep[:, 0].tolist() == [4, 4, 5, 5]
    with pytest.raises(KeyError, match="not all in the pool"):
        pool.arrays([0], "obs")
    rng = np.random.default_rng(0)
    left, right = pool.draw_pairs(200, rng, episodes=1)
    assert (left != right).all()
    assert set(pool.arrays(np.concatenate([left, right]), "obs")[:, 0, 0]) == {5.0}


def test_a_chunk_of_another_environment_or_shape_is_refused_by_name():
    pool = SegmentPool(segment_length=5, capacity=10)
    pool.add_chunk(chunk([0] * 5, range(5)), "a0")
    with pytest.raises(PoolError, match="env 'Other-v0'"):
        pool.add_chunk(chunk([0] * 5, range(5), env_id="Other-v0"), "a0")
    with pytest.raises(PoolError, match="obs has per-step shape \\[3\\]"):
        pool.add_chunk(chunk([1] * 5, range(5), obs_dim=3), "a0")


def test_member_returns_are_cached_per_model():
    pool = SegmentPool(segment_length=5, capacity=10)
    pool.add_chunk(chunk([0] * 20, range(20)), "a0")
    calls = []

    def score(obs, act):
        calls.append(len(obs))
        return np.stack([obs[:, :, 1].sum(1), -obs[:, :, 1].sum(1)])

    sids = pool.recent_sids()
    r = pool.member_returns(sids, score, key=1)
    np.testing.assert_allclose(r[0], [10, 35, 60, 85])
    pool.member_returns(sids[:2], score, key=1)
    assert calls == [4]
    assert pool.member_returns(sids, score, key=2, limit=3) is None
    assert pool.member_returns(sids, score, key=2) is not None and calls == [4, 3, 1]
