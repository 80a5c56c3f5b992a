"""Codec throughput on a 200-step HalfCheetah-sized trajectory chunk.

    python bench/codec.py [--json PATH]

Prints MB/s of encoded bytes for encode+decode (protobuf bytes, the wire path), for decode plus
the receiving role's check of the chunk against the env (``pbrl.bus.validate.check_chunk``), and for
the full numpy -> bytes -> numpy round trip (pack, encode, decode, unpack every array).
Goal: >= 300 MB/s.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:1] = [REPO]  # the repository root, not bench/ (see bench/_common.py)

import numpy as np  # noqa: E402

from bench._common import machine, report  # noqa: E402
from pbrl.bus import schema as S  # noqa: E402
from pbrl.bus import validate as V  # noqa: E402
from pbrl.bus.loadgen import make_chunk  # noqa: E402

FIELDS = ("obs", "action", "env_reward", "terminated", "truncated", "episode_id", "episode_step",
          "policy_version", "next_obs_step", "next_obs", "qpos", "qvel", "sim_time")


def measure(fn, payload_bytes: int, seconds: float = 1.0, repeats: int = 5) -> float:
    """Median MB/s over ``repeats`` timed windows of about ``seconds`` each."""
    n = 1
    while True:  # calibrate
        t = time.perf_counter()
        for _ in range(n):
            fn()
        if time.perf_counter() - t > seconds / 10:
            break
        n *= 2
    n = max(1, int(n * 10))
    rates = []
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(n):
            fn()
        rates.append(n * payload_bytes / (time.perf_counter() - t) / 1e6)
    return statistics.median(rates)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--json", help="write the figures to this file")
    parser.add_argument("--steps", type=int, default=200)
    args = parser.parse_args()

    chunk = make_chunk(args.steps, np.random.default_rng(0))
    S.stamp(chunk.header, "bench", "actor-0", 0)
    payload = S.encode(chunk)
    arrays = {f: S.unpack(getattr(chunk, f)).copy() for f in FIELDS}

    def wire():
        S.decode(S.encode(chunk), S.TrajectoryChunk, "bench")

    env = V.EnvSpec.of("HalfCheetah-v5")

    def decode_only():
        S.decode(payload, S.TrajectoryChunk, "bench")

    def decode_and_check():
        V.check_chunk(S.decode(payload, S.TrajectoryChunk, "bench"), "bench", env)

    def full():
        msg = S.TrajectoryChunk(env_id="HalfCheetah-v5")
        for f, a in arrays.items():
            S.pack(a, getattr(msg, f))
        S.stamp(msg.header, "bench", "actor-0", 0)
        back = S.decode(S.encode(msg), S.TrajectoryChunk, "bench")
        for f in FIELDS:
            S.unpack(getattr(back, f), f)

    result = {
        "chunk_steps": args.steps,
        "chunk_bytes": len(payload),
        "encode_decode_MBps": round(measure(wire, len(payload)), 1),
        "numpy_round_trip_MBps": round(measure(full, len(payload)), 1),
        "decode_MBps": round(measure(decode_only, len(payload)), 1),
        "decode_and_check_MBps": round(measure(decode_and_check, len(payload)), 1),
        "goal_MBps": 300,
        "machine": machine(),
    }
    report(result, args.json)


if __name__ == "__main__":
    main()
