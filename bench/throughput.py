"""Throughput of the distributed system against the same work in one process.

    python bench/throughput.py [--env HalfCheetah-v5] [--seconds 40] [--json PATH]

1. Env steps/s of 2 actor processes (SAC policy 256x256 inference, publishing chunks) with the
   learner consuming every chunk (filling its buffer, no updates), divided by the steps/s of the
   same 2 envs and policy stepped in one process without messaging. Goal >= 0.90.
2. The learner's SAC gradient updates/s (actors feeding it, UTD 1) divided by a minimal loop over
   the same torchrl loss, nets and batch (learner.sac.SAC.update on a filled buffer). Goal >= 0.95,
   and >= 100 updates/s on this machine.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:1] = [REPO]  # the repository root, not bench/ (see bench/_common.py)

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from torchrl.envs.utils import ExplorationType, set_exploration_type  # noqa: E402

from bench._common import Cluster, machine, report  # noqa: E402
from learner.config import SACConfig  # noqa: E402
from learner.sac import SAC  # noqa: E402
from learner.transitions import chunk_to_transitions  # noqa: E402
from pbrl import schema as S  # noqa: E402
from pbrl.bus import Bus  # noqa: E402
from pbrl.config import BusConfig  # noqa: E402
from pbrl.loadgen import make_chunk  # noqa: E402
from pbrl.policy_nets import act, build_policy, spec_for_env  # noqa: E402


def single_process_steps_per_s(env_id: str, envs: int, seconds: float) -> float:
    torch.set_num_threads(1)
    es = [gym.make(env_id) for _ in range(envs)]
    policy = build_policy(spec_for_env(es[0], "sac", [256, 256]))
    obs = [e.reset(seed=i)[0] for i, e in enumerate(es)]
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        with set_exploration_type(ExplorationType.RANDOM):
            actions, _ = act(policy, np.stack(obs).astype(np.float32))
        for i, e in enumerate(es):
            o, _, term, trunc, _ = e.step(actions[i])
            obs[i] = e.reset()[0] if term or trunc else o
        steps += envs
    return steps / (time.perf_counter() - start)


def minimal_updates_per_s(seconds: float) -> float:
    torch.set_num_threads(1)
    env = gym.make("HalfCheetah-v5")
    sac = SAC(spec_for_env(env, "sac", [256, 256]), SACConfig(buffer_size=20_000), 0)
    rng = np.random.default_rng(0)
    for i in range(40):
        sac.add(chunk_to_transitions(make_chunk(64, rng, episode=i)))
    for _ in range(5):
        sac.update()
    n, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        sac.update()
        n += 1
    return n / (time.perf_counter() - start)


def read_metrics(sub, seconds: float) -> dict[str, list[dict]]:
    out: dict[str, list[dict]] = {}
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        got = sub.get(timeout=0.5)
        if got is not None:
            out.setdefault(got.key.rsplit("/", 1)[1], []).append(dict(got.msg.values))
    return out


def distributed(env_id: str, seconds: float, learn: bool, logs: str) -> dict[str, list[dict]]:
    run = f"tp{os.getpid()}{int(learn)}"
    learner_args = ["learner", "--run", run, "--algo", "sac", "--env", env_id,
                    "--set", "metrics_interval_s=2", "--set", "eval_every_steps=0"]
    if learn:
        learner_args += ["--set", "sac.learning_starts=2000"]
    else:
        learner_args += ["--set", "sac.learning_starts=100000000"]
    with Cluster(logs) as cluster, Bus(BusConfig(connect=[cluster.endpoint]), run, "bench", "bench") as bus:
        metrics = bus.subscribe(bus.topics.key("metrics/*"), S.Metrics, capacity=1024)
        cluster.start("learner", *learner_args)
        for i in range(2):
            cluster.start(f"actor-{i}", "actor", "--run", run, "--id", f"actor-{i}", "--env", env_id,
                          "--seed-steps", "0", "--set", "metrics_interval_s=2")
        read_metrics(metrics, 15 if not learn else 30)  # start-up, and for SAC the warm-up steps
        return read_metrics(metrics, seconds)


def mean_of(samples: list[dict], key: str) -> float:
    values = [s[key] for s in samples if key in s and s[key] > 0]
    return float(np.mean(values)) if values else 0.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--env", default="HalfCheetah-v5")
    parser.add_argument("--seconds", type=float, default=40)
    parser.add_argument("--json")
    args = parser.parse_args()
    logs = tempfile.mkdtemp(prefix="pbrl-throughput-")

    single = single_process_steps_per_s(args.env, 2, args.seconds / 2)
    m = distributed(args.env, args.seconds, learn=False, logs=logs)
    system = sum(mean_of(m.get(f"actor-{i}", []), "env_steps_per_s") for i in range(2))
    minimal = minimal_updates_per_s(args.seconds / 2)
    m = distributed(args.env, args.seconds, learn=True, logs=logs)
    learner_ups = mean_of(m.get("learner", []), "updates_per_s")
    result = {
        "env": args.env,
        "single_process_env_steps_per_s": round(single, 1),
        "system_env_steps_per_s": round(system, 1),
        "env_steps_ratio": round(system / single, 3) if single else None,
        "env_steps_goal": 0.90,
        "minimal_loop_updates_per_s": round(minimal, 1),
        "learner_updates_per_s": round(learner_ups, 1),
        "updates_ratio": round(learner_ups / minimal, 3) if minimal else None,
        "updates_goal": 0.95,
        "updates_per_s_goal": 100,
        "torch_threads": 1,
        "machine": machine(),
        "logs": logs,
    }
    report(result, args.json)


if __name__ == "__main__":
    main()
