"""Reading a TrajectoryChunk: its arrays by name, for every role that takes chunks.

    arrays = read_chunk(chunk, topic)
    arrays.check_steps("action", "terminated")     # MessageError unless each has obs's T steps
    arrays.next_observations()                     # [T, *obs_shape]: step t's next observation
    arrays.segment_arrays()                        # the per-step arrays a Segment carries
    arrays.replay_seeds()                          # [T] reset seeds, where segments are re-simulated

:func:`read_chunk` checks only what it decodes (each Array's bytes against its dtype and shape):
a reader checks the step counts of the fields it uses (validate.check_chunk checks a received
chunk whole). An absent physics state reads as ``qpos``/``qvel`` [T, 0] float64 and ``sim_time``
[T] zeros, the layout a Segment stores; every other absent field reads as an empty array.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from pbrl.bus.schema import MessageError, TrajectoryChunk, unpack

# The per-step arrays of a Segment (pbrl.proto), cut from a chunk's fields of the same names.
SEGMENT_FIELDS = ("obs", "action", "env_reward", "qpos", "qvel", "sim_time")


@dataclass(frozen=True)
class ChunkArrays:
    """A chunk's arrays, read-only views of the message's bytes (T = the steps of ``obs``)."""

    obs: np.ndarray              # [T, *obs_shape]
    action: np.ndarray           # [T, *act_shape]
    env_reward: np.ndarray       # [T]
    terminated: np.ndarray       # [T] bool
    truncated: np.ndarray        # [T] bool
    episode_id: np.ndarray       # [T]
    episode_step: np.ndarray     # [T] step index within the episode
    policy_version: np.ndarray   # [T]
    next_obs_step: np.ndarray    # [K] the steps whose next observation is in next_obs
    next_obs: np.ndarray         # [K, *obs_shape]
    qpos: np.ndarray             # [T, nq] float64; [T, 0] when the chunk has no physics state
    qvel: np.ndarray             # [T, nv] float64; [T, 0] likewise
    sim_time: np.ndarray         # [T] float64; zeros when absent
    log_prob: np.ndarray         # [T] (PPO) or empty
    reset_seed: np.ndarray       # [T] or empty
    success: np.ndarray          # [T] bool (Meta-World) or empty
    topic: str = ""              # where the chunk came from, for the errors

    @property
    def steps(self) -> int:
        return len(self.obs)

    @property
    def done(self) -> np.ndarray:
        """[T] terminated | truncated: the step ends its episode."""
        return self.terminated | self.truncated

    def check_steps(self, *names: str) -> None:
        """Raise MessageError unless each named field has one entry per step."""
        for name in names:
            arr = getattr(self, name)
            got = len(arr) if arr.ndim else 0
            if got != self.steps:
                raise MessageError(self.topic, f"{name} has {got} steps, obs has {self.steps}")

    def next_observations(self) -> np.ndarray:
        """[T, *obs_shape]: obs[t + 1], or next_obs where next_obs_step names step t, in a dtype
        that holds both; MessageError when the last step's is missing."""
        if self.steps - 1 not in set(self.next_obs_step.tolist()):
            raise MessageError(self.topic, "chunk lacks the next observation of its last step")
        out = np.empty(self.obs.shape, np.result_type(self.obs, self.next_obs))
        out[:-1] = self.obs[1:]
        out[self.next_obs_step] = self.next_obs.reshape(-1, *self.obs.shape[1:])
        return out

    def segment_arrays(self) -> dict[str, np.ndarray]:
        """{field: [T, ...]} of SEGMENT_FIELDS; MessageError unless each, and each episode field
        segments are cut by, has T steps."""
        self.check_steps("episode_id", "episode_step", "terminated", "truncated", *SEGMENT_FIELDS)
        return {f: getattr(self, f) for f in SEGMENT_FIELDS}

    def replay_seeds(self) -> np.ndarray | None:
        """The per-step reset seeds [T] where the chunk's segments are re-simulated (it carries
        seeds and no physics state); None otherwise. MessageError for seeds that are not [T]
        integers."""
        seeds = self.reset_seed
        if seeds.size == 0 or self.qpos.size:
            return None
        if seeds.dtype.kind not in "iu" or seeds.shape != (self.steps,):
            raise MessageError(self.topic, f"reset_seed is {seeds.dtype} {list(seeds.shape)}, expected "
                                           f"[{self.steps}] integers (one per step)")
        return seeds


_MESSAGE_FIELDS = tuple(f.name for f in fields(ChunkArrays) if f.name != "topic")


def read_chunk(chunk: TrajectoryChunk, topic: str = "") -> ChunkArrays:
    """Every array of ``chunk``; MessageError (naming ``topic``) for an Array that does not decode."""
    arrays = {name: unpack(getattr(chunk, name), name, topic) for name in _MESSAGE_FIELDS}
    steps = len(arrays["obs"])
    for name in ("qpos", "qvel"):
        if arrays[name].size == 0:
            arrays[name] = np.zeros((steps, 0), np.float64)
    if arrays["sim_time"].size == 0:
        arrays["sim_time"] = np.zeros(steps, np.float64)
    return ChunkArrays(**arrays, topic=topic)
