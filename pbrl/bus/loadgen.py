"""Synthetic traffic for testing and benchmarking the bus and the recorder.

``python -m pbrl.bus.loadgen --run RUN --id pub-0 --count 1000 --steps 200`` publishes trajectory
chunks shaped like HalfCheetah's (17-dim observations, 6-dim actions, 9+9 physics state) on
``traj/<id>`` as fast as the bus takes them (blocking congestion control: nothing is dropped),
then prints one JSON line with what it sent.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import zlib

import numpy as np

from pbrl.bus.session import CACHE_CHUNKS, Bus
from pbrl.config import add_bus_arguments, bus_config_from_args
from pbrl.bus.schema import TrajectoryChunk, pack


def make_chunk(steps: int, rng: np.random.Generator, obs_dim: int = 17, act_dim: int = 6,
               nq: int = 9, nv: int = 9, episode: int = 0, first_step: int = 0) -> TrajectoryChunk:
    """A chunk of ``steps`` steps of random data from episode ``episode`` (no episode ends in it)."""
    t = np.arange(first_step, first_step + steps, dtype=np.int64)
    terminated = np.zeros(steps, bool)
    truncated = np.zeros(steps, bool)
    chunk = TrajectoryChunk(env_id="HalfCheetah-v5", env_index=0)
    pack(rng.standard_normal((steps, obs_dim), dtype=np.float32), chunk.obs)
    pack(rng.uniform(-1, 1, (steps, act_dim)).astype(np.float32), chunk.action)
    pack(rng.standard_normal(steps, dtype=np.float32), chunk.env_reward)
    pack(terminated, chunk.terminated)
    pack(truncated, chunk.truncated)
    pack(np.full(steps, episode, np.int64), chunk.episode_id)
    pack(t, chunk.episode_step)
    pack(np.zeros(steps, np.int64), chunk.policy_version)
    pack(np.array([steps - 1], np.int64), chunk.next_obs_step)
    pack(rng.standard_normal((1, obs_dim), dtype=np.float32), chunk.next_obs)
    pack(rng.standard_normal((steps, nq)), chunk.qpos)
    pack(rng.standard_normal((steps, nv)), chunk.qvel)
    pack(t * 0.05, chunk.sim_time)
    return chunk


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m pbrl.bus.loadgen", description=__doc__)
    add_bus_arguments(parser)
    parser.add_argument("--run", required=True)
    parser.add_argument("--id", required=True, help="source id; publishes on traj/<id>")
    parser.add_argument("--count", type=int, required=True, help="chunks to send")
    parser.add_argument("--steps", type=int, default=200, help="steps per chunk (default 200)")
    parser.add_argument("--rate", type=float, default=0.0, help="chunks per second (0: flat out)")
    parser.add_argument("--wait-for", default="recorder",
                        help="wait until a process of this role is live before sending ('' : don't)")
    parser.add_argument("--distinct", type=int, default=16,
                        help="distinct random chunks to cycle through (generation is not measured)")
    args = parser.parse_args(argv)

    rng = np.random.default_rng(zlib.crc32(args.id.encode()))
    chunks = [make_chunk(args.steps, rng, episode=i) for i in range(args.distinct)]
    with Bus(bus_config_from_args(args), args.run, role="loadgen", process_id=args.id) as bus:
        if args.wait_for:
            deadline = time.monotonic() + 30
            while not bus.members(args.wait_for):
                if time.monotonic() > deadline:
                    print(f"no {args.wait_for} came up within 30 s", file=sys.stderr)
                    return 1
                time.sleep(0.05)
        pub = bus.publisher(bus.topics.traj(args.id), cache=CACHE_CHUNKS)
        sent_bytes = 0
        start = time.perf_counter()
        for i in range(args.count):
            sent_bytes += len(pub.put(chunks[i % len(chunks)]))
            if args.rate > 0:
                pause = start + (i + 1) / args.rate - time.perf_counter()
                if pause > 0:
                    time.sleep(pause)
        elapsed = time.perf_counter() - start
        print(json.dumps({"id": args.id, "sent": args.count, "bytes": sent_bytes,
                          "seconds": elapsed}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
