"""Cutting trajectory chunks into segments that never cross an episode boundary."""

from __future__ import annotations

import numpy as np
import pytest

from pbrl.bus import schema as S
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


# ---------------------------------------------------------------------- re-simulation data


def cartpole_episodes(seeds, steps, rng):
    """Run CartPole-v1 from each reset seed (a noisy balancing policy, at most ``steps`` steps):
    per episode its seed, obs [T, 4], actions [T], rewards, and whether it ended by termination."""
    import gymnasium as gym

    env = gym.make("CartPole-v1", max_episode_steps=steps)
    out = []
    for seed in seeds:
        obs, _ = env.reset(seed=seed)
        o, a, r = [], [], []
        while True:
            act = int(obs[2] + 0.5 * obs[3] > 0) if rng.random() > 0.2 else int(rng.integers(2))
            o.append(obs)
            a.append(act)
            obs, rew, term, trunc, _ = env.step(act)
            r.append(rew)
            if term or trunc:
                break
        out.append({"seed": seed, "obs": np.array(o, np.float32), "action": np.array(a, np.int64),
                    "reward": np.array(r, np.float32), "terminated": term})
    env.close()
    return out


def cartpole_chunks(episodes, chunk_steps, first_episode_id=0):
    """The episodes back to back as one actor's stream, cut into chunks of ``chunk_steps`` steps
    (so chunks straddle episodes), each step carrying its episode's reset seed and no qpos."""
    cols = {k: [] for k in ("obs", "action", "reward", "terminated", "truncated", "episode_id",
                            "episode_step", "reset_seed")}
    for i, ep in enumerate(episodes):
        T = len(ep["action"])
        end = np.zeros(T, bool)
        end[-1] = True
        for k, v in (("obs", ep["obs"]), ("action", ep["action"]), ("reward", ep["reward"]),
                     ("terminated", end & ep["terminated"]), ("truncated", end & (not ep["terminated"])),
                     ("episode_id", np.full(T, first_episode_id + i, np.int64)),
                     ("episode_step", np.arange(T, dtype=np.int64)),
                     ("reset_seed", np.full(T, ep["seed"], np.int64))):
            cols[k].append(v)
    cols = {k: np.concatenate(v) for k, v in cols.items()}
    chunks = []
    for lo in range(0, len(cols["action"]), chunk_steps):
        part = {k: v[lo:lo + chunk_steps] for k, v in cols.items()}
        c = S.TrajectoryChunk(env_id="CartPole-v1")
        for k in ("obs", "action", "terminated", "truncated", "episode_id", "episode_step", "reset_seed"):
            S.pack(part[k], getattr(c, k))
        S.pack(part["reward"], c.env_reward)
        chunks.append(c)
    return chunks


def resimulate(seed, prefix, actions):
    """env.reset(seed), the prefix's actions, then ``actions``: the observations before each of them."""
    import gymnasium as gym

    env = gym.make("CartPole-v1", max_episode_steps=10_000)
    obs, _ = env.reset(seed=seed)
    for a in prefix:
        obs, *_ = env.step(int(a))
    seen = []
    for a in actions:
        seen.append(obs)
        obs, *_ = env.step(int(a))
    env.close()
    return np.array(seen, np.float32)


def test_cartpole_segments_carry_their_reset_seed_and_prefix_and_resimulate_to_their_obs():
    episodes = cartpole_episodes([101, 202, 303], 150, np.random.default_rng(0))
    assert all(len(ep["action"]) > 40 for ep in episodes), "episodes should span several chunks"
    pool = SegmentPool(segment_length=10, capacity=1000)
    for c in cartpole_chunks(episodes, 16):
        pool.add_chunk(c, "actor-0")
    by_id = dict(enumerate(episodes))
    sids = pool.recent_sids()
    assert len(sids) == sum(len(ep["action"]) // 10 for ep in episodes)
    starts = set()
    for sid in sids:
        seg = S.Segment.FromString(pool.segment(int(sid)).SerializeToString())   # as it travels
        ep = by_id[seg.episode_id]
        assert seg.reset_seed == ep["seed"]
        prefix = S.unpack(seg.prefix_action)
        assert prefix.shape == (seg.start_step,) and prefix.dtype == np.int64
        np.testing.assert_array_equal(prefix, ep["action"][:seg.start_step])
        obs = S.unpack(seg.obs)
        np.testing.assert_array_equal(resimulate(seg.reset_seed, prefix, S.unpack(seg.action)), obs)
        seed, replay_prefix = pool.replay(int(sid))
        assert seed == ep["seed"] and np.array_equal(replay_prefix, prefix)
        starts.add(seg.start_step)
    assert {0, 10, 40} <= starts
    assert pool.stats["segments_no_prefix"] == 0


def test_a_stream_first_seen_mid_episode_gives_no_prefix_and_is_counted():
    episodes = cartpole_episodes([7, 8], 80, np.random.default_rng(1))
    chunks = cartpole_chunks(episodes, 16)
    pool = SegmentPool(segment_length=10, capacity=1000)
    first = S.unpack(chunks[2].episode_step)[0]
    assert first > 0 and S.unpack(chunks[2].episode_id)[0] == 0
    for c in chunks[2:]:   # the pool starts (say after a restart) with episode 0 under way
        pool.add_chunk(c, "actor-0")
    segs = [pool.segment(int(sid)) for sid in pool.recent_sids()]
    late = [s for s in segs if s.episode_id == 0]
    fresh = [s for s in segs if s.episode_id == 1]
    assert late and fresh
    assert all(s.reset_seed == -1 and not S.unpack(s.prefix_action).size for s in late)
    assert pool.stats["segments_no_prefix"] == len(late)
    assert all(s.reset_seed == 8 for s in fresh)
    assert [pool.replay(int(sid)) is None for sid in pool.recent_sids()] == [s.episode_id == 0 for s in segs]
    for s in fresh:
        np.testing.assert_array_equal(resimulate(8, S.unpack(s.prefix_action), S.unpack(s.action)), S.unpack(s.obs))


def test_a_gap_mid_episode_ends_the_prefixes_of_that_episode():
    (ep,) = cartpole_episodes([5], 80, np.random.default_rng(2))
    chunks = cartpole_chunks([ep], 16)
    pool = SegmentPool(segment_length=10, capacity=1000)
    for i, c in enumerate(chunks):
        if i != 1:   # chunk 1 (steps 16..31) is lost
            pool.add_chunk(c, "actor-0")
    segs = [pool.segment(int(sid)) for sid in pool.recent_sids()]
    assert [s.start_step for s in segs][:1] == [0] and segs[0].reset_seed == 5
    assert all(s.reset_seed == -1 for s in segs[1:]) and len(segs) > 1
    assert pool.stats["segments_no_prefix"] == len(segs) - 1


def test_segments_with_a_physics_state_get_no_prefix_and_are_not_counted():
    pool = SegmentPool(segment_length=5, capacity=10)
    c = chunk([0] * 12, range(12))                         # qpos [12, 3]
    S.pack(np.full(12, 9, np.int64), c.reset_seed)
    pool.add_chunk(c, "a0")
    segs = [pool.segment(int(sid)) for sid in pool.recent_sids()]
    assert [s.reset_seed for s in segs] == [-1, -1] and not S.unpack(segs[1].prefix_action).size
    assert pool.stats["segments_no_prefix"] == 0
    plain = SegmentPool(segment_length=5, capacity=10)   # no reset_seed at all: -1 too
    plain.add_chunk(chunk([0] * 5, range(5)), "a0")
    assert plain.segment(0).reset_seed == -1


def test_a_chunk_whose_reset_seed_changes_within_an_episode_is_refused_untouched():
    (ep,) = cartpole_episodes([3], 40, np.random.default_rng(3))
    c = cartpole_chunks([ep], 40)[0]
    seeds = np.full(len(S.unpack(c.action)), 3, np.int64)
    seeds[5] = 4
    S.pack(seeds, c.reset_seed)
    pool = SegmentPool(segment_length=10, capacity=10)
    with pytest.raises(PoolError, match="reset_seed changes within episode 0"):
        pool.add_chunk(c, "a0")
    assert pool.stats["chunks"] == 0 and len(pool) == 0 and pool.env_id == ""
    S.pack(seeds.astype(np.float32), c.reset_seed)
    with pytest.raises(PoolError, match="reset_seed is float32"):
        pool.add_chunk(c, "a0")


def test_the_ring_lets_go_of_an_episodes_actions_with_its_segments():
    import gc
    import weakref

    episodes = cartpole_episodes(range(20, 32), 60, np.random.default_rng(4))
    pool = SegmentPool(segment_length=10, capacity=6)
    chunks = cartpole_chunks(episodes, 16)
    steps_of_0 = len(episodes[0]["action"])
    n0 = -(-steps_of_0 // 16)   # the chunks that hold episode 0 (the last one also starts episode 1)
    for c in chunks[:n0]:
        pool.add_chunk(c, "a0")
    prefixes = [pool.replay(int(s))[1] for s in pool.recent_sids() if pool.segment(int(s)).episode_id == 0]
    assert len(prefixes) == steps_of_0 // 10
    held = [weakref.ref(p.base) for p in prefixes if p.base is not None]
    assert held
    del prefixes
    for c in chunks[n0:]:
        pool.add_chunk(c, "a0")
    assert all(pool.segment(int(s)).episode_id > 0 for s in pool.recent_sids())
    gc.collect()
    assert all(h() is None for h in held), "a dropped episode's actions are still held"


def test_an_episode_reset_without_a_seed_gives_no_prefix_and_is_counted():
    (ep,) = cartpole_episodes([0], 30, np.random.default_rng(5))
    ep["seed"] = -1   # the actor's way of saying it did not seed this reset
    pool = SegmentPool(segment_length=10, capacity=10)
    for c in cartpole_chunks([ep], 16):
        pool.add_chunk(c, "a0")
    assert [pool.segment(int(s)).reset_seed for s in pool.recent_sids()] == [-1] * 3
    assert pool.stats["segments_no_prefix"] == 3


def test_queries_carry_the_re_simulation_data_and_the_journal_keeps_it(tmp_path, run_id):
    from pbrl.bus.session import Bus
    from pbrl.config import BusConfig
    from pbrl.bus.ports import free_port
    from reward_service.config import RewardServiceConfig
    from reward_service.queries import QueryBook
    from reward_service.service import RewardService
    from reward_service.store import StateStore

    episodes = cartpole_episodes([41, 42], 60, np.random.default_rng(6))
    seeds = {i: ep["seed"] for i, ep in enumerate(episodes)}
    store = StateStore(tmp_path)
    bus = Bus(BusConfig(mode="peer", connect=[], listen=[f"tcp/127.0.0.1:{free_port()}"]), run_id,
              role="reward-service", process_id="reward")
    try:
        service = RewardService(RewardServiceConfig(acquisition="uniform", segment_length=10), bus, store)
        for c in cartpole_chunks(episodes, 16):
            service.pool.add_chunk(c, "actor-0")
        issued = service.acquire(6)
        assert len(issued) == 6
    finally:
        bus.close()
        store.close()
    book = QueryBook(StateStore(tmp_path))
    assert list(book.pending) == [q.query_id for q in issued]
    for q in book.pending.values():
        for seg in (q.left, q.right):
            assert seg.reset_seed == seeds[seg.episode_id]
            prefix = S.unpack(seg.prefix_action)
            np.testing.assert_array_equal(prefix, episodes[seg.episode_id]["action"][:seg.start_step])
            np.testing.assert_array_equal(resimulate(seg.reset_seed, prefix, S.unpack(seg.action)), S.unpack(seg.obs))
    book.store.close()
