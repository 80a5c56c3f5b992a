"""The chunk reader (pbrl.bus.chunks) against the arrays a chunk was packed from."""

from __future__ import annotations

import numpy as np
import pytest

from pbrl.bus import schema as S
from pbrl.bus.chunks import SEGMENT_FIELDS, read_chunk

T = 7
TOPIC = "pbrl/run/traj/actor-0"


def known_arrays(rng: np.random.Generator, physics: bool) -> dict[str, np.ndarray]:
    """Arrays of a chunk whose episode 4 ends at step 2 and episode 5 runs on past the chunk."""
    arrays = {
        "obs": rng.standard_normal((T, 3, 2), dtype=np.float32),
        "action": rng.uniform(-1, 1, (T, 2)).astype(np.float32),
        "env_reward": rng.standard_normal(T, dtype=np.float32),
        "terminated": np.array([0, 0, 1, 0, 0, 0, 0], bool),
        "truncated": np.array([0, 0, 0, 0, 0, 0, 1], bool),
        "episode_id": np.array([4, 4, 4, 5, 5, 5, 5], np.int64),
        "episode_step": np.array([8, 9, 10, 0, 1, 2, 3], np.int64),
        "policy_version": np.arange(T, dtype=np.int64),
        "next_obs_step": np.array([2, 6], np.int64),
        "next_obs": rng.standard_normal((2, 3, 2), dtype=np.float32),
        "log_prob": rng.standard_normal(T, dtype=np.float32),
        "reset_seed": np.array([11, 11, 11, 12, 12, 12, 12], np.int64),
        "success": np.array([0, 0, 1, 0, 0, 0, 0], bool),
    }
    if physics:
        arrays |= {"qpos": rng.standard_normal((T, 4)), "qvel": rng.standard_normal((T, 3)),
                   "sim_time": np.arange(T) * 0.02}
    return arrays


def received(arrays: dict[str, np.ndarray]) -> S.TrajectoryChunk:
    chunk = S.TrajectoryChunk(env_id="Toy-v0", env_index=1)
    for name, value in arrays.items():
        S.pack(value, getattr(chunk, name))
    S.stamp(chunk.header, "run", "actor-0", seq=0)
    return S.decode(S.encode(chunk), S.TrajectoryChunk, TOPIC)


@pytest.mark.parametrize("physics", [True, False])
def test_every_array_reads_back_as_it_was_packed(physics):
    truth = known_arrays(np.random.default_rng(0), physics)
    read = read_chunk(received(truth), TOPIC)
    assert read.steps == T and read.topic == TOPIC
    for name, value in truth.items():
        got = getattr(read, name)
        assert got.dtype == value.dtype and got.shape == value.shape, name
        np.testing.assert_array_equal(got, value, err_msg=name)
    np.testing.assert_array_equal(read.done, truth["terminated"] | truth["truncated"])
    read.check_steps("action", "env_reward", "terminated", "truncated", "episode_id", "episode_step",
                     "policy_version", "log_prob", "reset_seed", "success", *SEGMENT_FIELDS)
    segment = read.segment_arrays()
    assert list(segment) == ["obs", "action", "env_reward", "qpos", "qvel", "sim_time"]
    for name in ("obs", "action", "env_reward"):
        np.testing.assert_array_equal(segment[name], truth[name])


def test_next_observations_follow_obs_except_where_the_chunk_gives_them():
    truth = known_arrays(np.random.default_rng(1), physics=True)
    expected = np.stack([truth["obs"][1], truth["obs"][2], truth["next_obs"][0], truth["obs"][4],
                         truth["obs"][5], truth["obs"][6], truth["next_obs"][1]])
    got = read_chunk(received(truth), TOPIC).next_observations()
    assert got.dtype == np.float32
    np.testing.assert_array_equal(got, expected)


def test_an_absent_physics_state_reads_as_the_segments_layout_and_asks_for_replay():
    truth = known_arrays(np.random.default_rng(2), physics=False)
    read = read_chunk(received(truth), TOPIC)
    assert read.qpos.shape == (T, 0) and read.qvel.shape == (T, 0) and read.qpos.dtype == np.float64
    np.testing.assert_array_equal(read.sim_time, np.zeros(T))
    np.testing.assert_array_equal(read.replay_seeds(), truth["reset_seed"])
    # a chunk with a physics state is rendered from it, whatever seeds it carries
    assert read_chunk(received(known_arrays(np.random.default_rng(2), physics=True))).replay_seeds() is None
    without_seeds = known_arrays(np.random.default_rng(2), physics=False)
    del without_seeds["reset_seed"], without_seeds["log_prob"], without_seeds["success"]
    read = read_chunk(received(without_seeds))
    assert read.replay_seeds() is None and read.log_prob.size == 0 and read.success.size == 0


def test_what_a_reader_cannot_use_is_a_message_error_naming_topic_and_field():
    rng = np.random.default_rng(3)
    short = known_arrays(rng, physics=True) | {"episode_step": np.arange(T - 1)}
    with pytest.raises(S.MessageError, match="episode_step has 6 steps, obs has 7") as err:
        read_chunk(received(short), TOPIC).check_steps("episode_id", "episode_step")
    assert err.value.topic == TOPIC
    no_actions = known_arrays(rng, physics=True)
    del no_actions["action"]
    with pytest.raises(S.MessageError, match="action has 0 steps, obs has 7"):
        read_chunk(received(no_actions), TOPIC).segment_arrays()
    open_end = known_arrays(rng, physics=True) | {"next_obs_step": np.array([2]),
                                                   "next_obs": rng.standard_normal((1, 3, 2), dtype=np.float32)}
    with pytest.raises(S.MessageError, match="lacks the next observation of its last step"):
        read_chunk(received(open_end), TOPIC).next_observations()
    float_seeds = known_arrays(rng, physics=False) | {"reset_seed": np.ones(T, np.float32)}
    with pytest.raises(S.MessageError, match=r"reset_seed is float32 \[7\], expected \[7\] integers"):
        read_chunk(received(float_seeds), TOPIC).replay_seeds()
