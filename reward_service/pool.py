"""The segment pool: fixed-length pieces of recent episodes, cut from trajectory chunks.

Chunks of one stream (``header.source_id``, ``env_index``) continue each other; an episode may
span chunks, and a chunk may hold the end of one episode and the start of the next. Segments are
cut back to back from an episode's first step and never cross an episode boundary. The last
``< segment_length`` steps of an episode are dropped or padded (the final step repeated), as
configured, and counted either way. A stream that does not continue where it left off (a new
incarnation, an episode that changes without an end flag, a skipped step, a changed reset seed)
loses its unfinished steps, counted as ``steps_dropped_gap``.

The pool is a ring of the ``capacity`` most recent segments. Each segment has a serial id
(``sid``); ``sid`` is in the pool while ``sid >= next_sid - capacity``.

Re-simulation. A labeler renders a MuJoCo segment from its physics state (qpos, qvel); an env
without one (CartPole, the gridworld) can only be replayed: ``env.reset(seed=reset_seed)``, then
the episode's actions before the segment (``prefix_action``), then the segment's own. So for
chunks that carry ``reset_seed`` and no qpos, a stream keeps every action of its open episode from
step 0, and each segment cut from it gets the episode's seed and a view of the actions before its
``start_step``. The views of one episode share one append-only buffer that grows by doubling, so
an episode costs less than 4x its actions however many segments it has (CartPole, 8 bytes a
step: the 500 episodes of 500 steps in a pool of 5,000 50-step segments take under 8 MB, against
2 MB for the segments' own actions), and a segment's view goes when the ring drops the segment.
A stream first seen after its episode's step 0 (the pool started mid-episode, e.g. after a
restart, or a gap) cannot give the full prefix: its segments get ``reset_seed`` -1 and no prefix,
counted as ``segments_no_prefix``; so do those of an episode whose seed is negative (an actor that
did not seed the reset). Segments with a physics state get -1 and no prefix.

The pool is not saved: a restarted service starts with an empty one (its streams then start
mid-episode). What a query asked survives in the state journal, which stores the whole
PreferenceQuery, the segments' reset_seed and prefix_action included.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pbrl.bus.chunks import SEGMENT_FIELDS, read_chunk
from pbrl.bus.schema import MessageError, Segment, TrajectoryChunk, pack


class PoolError(ValueError):
    """A chunk the pool cannot take (inconsistent arrays, another environment's shapes)."""


class _ActionLog:
    """An episode's actions from step 0, append-only; :meth:`prefix` hands out views, which stay
    valid when the buffer is reallocated (the old one lives on under them)."""

    def __init__(self, first: np.ndarray):
        self._buf = np.array(first)
        self.n = len(first)

    def append(self, actions: np.ndarray) -> None:
        end = self.n + len(actions)
        if end > len(self._buf):
            grown = np.empty((max(end, 2 * len(self._buf)), *self._buf.shape[1:]), self._buf.dtype)
            grown[:self.n] = self._buf[:self.n]
            self._buf = grown
        self._buf[self.n:end] = actions
        self.n = end

    def prefix(self, steps: int) -> np.ndarray:
        if steps == 0:   # not a view: an empty view would keep the buffer alive
            return np.empty((0, *self._buf.shape[1:]), self._buf.dtype)
        view = self._buf[:steps]
        view.flags.writeable = False
        return view


@dataclass
class _Stream:
    incarnation: int
    episode_id: int
    next_step: int          # episode_step expected next
    start_step: int         # episode step of buffered[0]
    serial: int             # pool-wide episode number
    seed: int = -1          # the episode's reset seed where re-simulation is wanted, else -1
    actions: _ActionLog | None = None   # every action since step 0, for segments' prefixes
    no_prefix: bool = False  # re-simulation wanted but impossible (first seen mid-episode)
    buffered: dict[str, list[np.ndarray]] = field(default_factory=lambda: {f: [] for f in SEGMENT_FIELDS})
    length: int = 0


class SegmentPool:
    def __init__(self, segment_length: int, capacity: int, short_tail: str = "drop"):
        self.H = segment_length
        self.capacity = capacity
        self.short_tail = short_tail
        self.next_sid = 0
        self.env_id = ""
        self.episodes = 0                 # episodes seen (serials handed out)
        self.stats = {"chunks": 0, "env_steps": 0, "segments": 0, "segments_padded": 0,
                      "steps_dropped_short": 0, "steps_dropped_gap": 0, "segments_no_prefix": 0}
        self._streams: dict[tuple[str, int], _Stream] = {}
        self._data: dict[str, np.ndarray] | None = None
        self._source = [""] * capacity
        self._env_index = np.zeros(capacity, np.int64)
        self._episode_id = np.zeros(capacity, np.int64)
        self._start_step = np.zeros(capacity, np.int64)
        self._serial = np.zeros(capacity, np.int64)
        self._seed = np.full(capacity, -1, np.int64)
        self._prefix: list[np.ndarray | None] = [None] * capacity
        self._returns: np.ndarray | None = None   # [K, capacity] cached raw returns
        self._returns_ok = np.zeros(capacity, bool)
        self._returns_key: object = None

    def __len__(self) -> int:
        return min(self.next_sid, self.capacity)

    @property
    def oldest_sid(self) -> int:
        return max(0, self.next_sid - self.capacity)

    @property
    def obs_shape(self) -> tuple[int, ...]:
        return self._data["obs"].shape[2:] if self._data is not None else ()

    # ------------------------------------------------------------------ intake

    def add_chunk(self, chunk: TrajectoryChunk, source_id: str, incarnation: int = 0) -> int:
        """Cut a chunk into the pool; returns the number of segments it completed."""
        read = read_chunk(chunk)
        try:
            arrays = read.segment_arrays()
            seeds = read.replay_seeds()
        except MessageError as exc:
            raise PoolError(f"chunk from {source_id}: {exc.problem}") from None
        self._check_shapes(arrays)
        episode_id, episode_step, done = read.episode_id, read.episode_step, read.done
        steps = read.steps
        pieces = []   # (first, last) of each episode's steps in the chunk
        start = 0
        for t in range(steps):
            if t == steps - 1 or done[t] or episode_id[t + 1] != episode_id[t]:
                pieces.append((start, t))
                start = t + 1
        if seeds is not None:
            for a, b in pieces:
                if (seeds[a:b + 1] != seeds[a]).any():
                    raise PoolError(f"chunk from {source_id}: reset_seed changes within episode "
                                    f"{episode_id[a]} (steps {episode_step[a]}..{episode_step[b]}); an "
                                    "episode has one reset seed")
        if not self.env_id:
            self.env_id = chunk.env_id
        elif chunk.env_id != self.env_id:
            raise PoolError(f"chunk from {source_id} is of env {chunk.env_id!r}; this pool holds "
                            f"{self.env_id!r}: run one reward service per environment")
        self.stats["chunks"] += 1
        self.stats["env_steps"] += steps
        key = (source_id, int(chunk.env_index))
        made = 0
        for a, b in pieces:
            made += self._extend(key, incarnation, chunk.env_index, int(episode_id[a]),
                                 int(episode_step[a]), int(episode_step[b]),
                                 {k: v[a:b + 1] for k, v in arrays.items()}, bool(done[b]),
                                 None if seeds is None else int(seeds[a]))
        return made

    def _check_shapes(self, arrays: dict[str, np.ndarray]) -> None:
        if self._data is None:
            return
        for f in ("obs", "action", "qpos", "qvel"):
            if arrays[f].shape[1:] != self._data[f].shape[2:]:
                raise PoolError(f"chunk {f} has per-step shape {list(arrays[f].shape[1:])}, this pool "
                                f"holds {list(self._data[f].shape[2:])}")

    def _extend(self, key, incarnation, env_index, episode_id, first_step, last_step, arrays, ends,
                seed: int | None) -> int:
        stream = self._streams.get(key)
        seed_value = -1 if seed is None else seed
        continues = (stream is not None and stream.incarnation == incarnation
                     and stream.episode_id == episode_id and stream.next_step == first_step
                     and stream.seed == seed_value)
        if not continues:
            if stream is not None:
                self.stats["steps_dropped_gap"] += stream.length
            stream = _Stream(incarnation, episode_id, first_step, first_step, self.episodes, seed_value)
            if seed is not None:
                if first_step == 0 and seed >= 0:
                    stream.actions = _ActionLog(arrays["action"])
                else:
                    stream.no_prefix = True
            self.episodes += 1
            self._streams[key] = stream
        elif stream.actions is not None:
            stream.actions.append(arrays["action"])
        for f, v in arrays.items():
            stream.buffered[f].append(v)
        stream.length += len(arrays["obs"])
        stream.next_step = last_step + 1
        made = 0
        if stream.length >= self.H:
            joined = {f: np.concatenate(v) for f, v in stream.buffered.items()}
            n_full = stream.length // self.H
            for i in range(n_full):
                self._store(key[0], env_index, stream, {f: v[i * self.H:(i + 1) * self.H] for f, v in joined.items()})
                stream.start_step += self.H
                made += 1
            rest = n_full * self.H
            stream.buffered = {f: [v[rest:]] for f, v in joined.items()}
            stream.length -= rest
        if ends:
            if stream.length:
                if self.short_tail == "pad":
                    joined = {f: np.concatenate(v) for f, v in stream.buffered.items()}
                    pad = self.H - stream.length
                    self._store(key[0], env_index, stream,
                                {f: np.concatenate([v, np.repeat(v[-1:], pad, axis=0)]) for f, v in joined.items()})
                    self.stats["segments_padded"] += 1
                    made += 1
                else:
                    self.stats["steps_dropped_short"] += stream.length
            del self._streams[key]
        return made

    def _store(self, source_id: str, env_index: int, stream: _Stream, seg: dict[str, np.ndarray]) -> None:
        if self._data is None:
            self._data = {f: np.zeros((self.capacity, self.H, *v.shape[1:]), v.dtype) for f, v in seg.items()}
        slot = self.next_sid % self.capacity
        for f, v in seg.items():
            self._data[f][slot] = v
        self._source[slot] = source_id
        self._env_index[slot] = env_index
        self._episode_id[slot] = stream.episode_id
        self._start_step[slot] = stream.start_step
        self._serial[slot] = stream.serial
        if stream.actions is not None:
            self._seed[slot] = stream.seed
            self._prefix[slot] = stream.actions.prefix(stream.start_step)
        else:
            self._seed[slot] = -1
            self._prefix[slot] = None
            self.stats["segments_no_prefix"] += stream.no_prefix
        self._returns_ok[slot] = False
        self.next_sid += 1
        self.stats["segments"] += 1

    # ------------------------------------------------------------------ reading

    def _slots(self, sids) -> np.ndarray:
        sids = np.asarray(sids, np.int64)
        if sids.size and (sids.min() < self.oldest_sid or sids.max() >= self.next_sid):
            raise KeyError(f"segments {sids.min()}..{sids.max()} are not all in the pool "
                           f"({self.oldest_sid}..{self.next_sid - 1})")
        return sids % self.capacity

    def arrays(self, sids, name: str) -> np.ndarray:
        """One stored field of segments ``sids``: [n, H, ...]."""
        return self._data[name][self._slots(sids)]

    def segment(self, sid: int) -> Segment:
        """Everything a labeler needs to show and judge one segment."""
        slot = int(self._slots([sid])[0])
        seg = Segment(source_id=self._source[slot], env_index=int(self._env_index[slot]),
                      episode_id=int(self._episode_id[slot]), start_step=int(self._start_step[slot]),
                      reset_seed=int(self._seed[slot]))
        for f in SEGMENT_FIELDS:
            pack(self._data[f][slot], getattr(seg, f))
        if self._prefix[slot] is not None:
            pack(self._prefix[slot], seg.prefix_action)
        return seg

    def replay(self, sid: int) -> tuple[int, np.ndarray] | None:
        """(reset seed, the episode's actions before the segment [start_step, *act_shape]) of
        segment ``sid``; None where it cannot be re-simulated (see the module's docstring)."""
        slot = int(self._slots([sid])[0])
        prefix = self._prefix[slot]
        return None if prefix is None else (int(self._seed[slot]), prefix)

    def recent_sids(self, episodes: int = 0) -> np.ndarray:
        """The pool's segments, or only those of its ``episodes`` most recent episodes."""
        sids = np.arange(self.oldest_sid, self.next_sid)
        if episodes and len(sids):
            serial = self._serial[sids % self.capacity]
            sids = sids[serial > serial.max() - episodes]
        return sids

    def draw_pairs(self, n: int, rng: np.random.Generator, episodes: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """``n`` random pairs of distinct segments (from the last ``episodes`` episodes if given)."""
        sids = self.recent_sids(episodes)
        if len(sids) < 2:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        left = rng.integers(0, len(sids), n)
        right = (left + rng.integers(1, len(sids), n)) % len(sids)
        return sids[left], sids[right]

    def sample_sids(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """Up to ``n`` distinct segments of the pool, drawn uniformly, in sid order (all when it
        holds no more than ``n``)."""
        sids = self.recent_sids()
        if len(sids) <= n:
            return sids
        return np.sort(rng.choice(sids, n, replace=False))

    def sample_steps(self, n: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """``n`` random steps of the pool's segments: {"obs": [n, ...], "action": ..., "env_reward": [n]}."""
        sids = self.recent_sids()
        pick = rng.integers(0, len(sids), n)
        t = rng.integers(0, self.H, n)
        slots = sids[pick] % self.capacity
        return {f: self._data[f][slots, t] for f in ("obs", "action", "env_reward")}

    # ------------------------------------------------------------------ cached member returns

    def member_returns(self, sids, score, key, limit: int | None = None) -> np.ndarray | None:
        """Raw returns [K, n] of segments ``sids`` under the model identified by ``key``.

        ``score(obs [m, H, ...], action [m, H, ...]) -> [K, m]`` computes the missing ones; a new
        ``key`` (a new model) forgets the cache. With ``limit``, at most that many are computed
        and None is returned when some are still missing."""
        slots = self._slots(sids)
        if key != self._returns_key:
            self._returns_ok[:] = False
            self._returns_key = key
        missing = np.unique(slots[~self._returns_ok[slots]])
        if limit is not None:
            missing = missing[:limit]
        if len(missing):
            got = np.asarray(score(self._data["obs"][missing], self._data["action"][missing]), np.float32)
            if self._returns is None or self._returns.shape[0] != got.shape[0]:
                self._returns = np.zeros((got.shape[0], self.capacity), np.float32)
                self._returns_ok[:] = False
            self._returns[:, missing] = got
            self._returns_ok[missing] = True
        if not self._returns_ok[slots].all():
            return None
        return self._returns[:, slots]
