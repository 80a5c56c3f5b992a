"""Learning on the environment's own reward: the baseline every preference run is compared to.

    python bench/learn_true_reward.py [--algo sac|ppo|both] [--sac-steps 100000] [--ppo-steps 500000] [--json PATH]

SAC on HalfCheetah-v5 (goal: evaluation return >= 6000 at 100k env steps) and PPO on Hopper-v5
(goal >= 1500 at 500k), each as 1 learner, its evaluator and 2 actor processes through a router. Prints the
evaluation-return curve (deterministic policy, true reward) against env steps, and wall time.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import tempfile
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:1] = [REPO]  # the repository root, not bench/ (see bench/_common.py)

from bench._common import Cluster, machine  # noqa: E402
from pbrl.algorithms import POLICY_LEARNERS  # noqa: E402

EVAL = re.compile(r"at (\d+) env steps: eval return (-?[\d.]+)")  # the evaluator's log lines


def run(algo: str, env: str, steps: int, eval_every: int, actors: int, extra: list[str]) -> dict:
    logs = tempfile.mkdtemp(prefix=f"pbrl-{algo}-")
    run_id = f"{algo}{os.getpid()}"
    start = time.monotonic()
    with Cluster(logs) as cluster:
        schedule = ["--set", f"eval_every_steps={eval_every}", "--set", "eval_episodes=5"]
        evaluator = cluster.start("evaluator", "evaluator", "--run", run_id, "--env", env, *schedule)
        learner = cluster.start("learner", "learner", "--run", run_id, "--algo", algo, "--env", env,
                                "--total-env-steps", str(steps), *schedule, *extra)
        for i in range(actors):
            seed_steps = ["--seed-steps", str(5000 // actors)] if POLICY_LEARNERS[algo].seed_steps else []
            cluster.start(f"actor-{i}", "actor", "--run", run_id, "--id", f"actor-{i}", "--env", env,
                          "--seed", str(i), *seed_steps)
        learner.wait()
        evaluator.wait()  # it exits after evaluating the learner's final policy
    wall = time.monotonic() - start
    text = open(os.path.join(logs, "evaluator.log")).read()
    curve = [(int(s), float(r)) for s, r in EVAL.findall(text)]
    return {"algo": algo, "env": env, "env_steps": steps, "actors": actors, "wall_s": round(wall, 1),
            "curve": curve, "final_eval_return": curve[-1][1] if curve else None, "logs": logs}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--algo", choices=("sac", "ppo", "both"), default="both")
    parser.add_argument("--sac-env", default="HalfCheetah-v5")
    parser.add_argument("--sac-steps", type=int, default=100_000)
    parser.add_argument("--ppo-env", default="Hopper-v5")
    parser.add_argument("--ppo-steps", type=int, default=500_000)
    parser.add_argument("--actors", type=int, default=2)
    parser.add_argument("--json")
    args = parser.parse_args()
    results = []
    if args.algo in ("sac", "both"):
        results.append(run("sac", args.sac_env, args.sac_steps, max(args.sac_steps // 10, 1000),
                           args.actors, []))
        results[-1]["goal"] = 6000
    if args.algo in ("ppo", "both"):
        results.append(run("ppo", args.ppo_env, args.ppo_steps, max(args.ppo_steps // 10, 1000),
                           args.actors, []))
        results[-1]["goal"] = 1500
    for r in results:
        print(f"{r['algo']} on {r['env']}: {r['env_steps']} env steps, {r['actors']} actors, "
              f"wall {r['wall_s']} s, final eval return {r['final_eval_return']} (goal {r['goal']})")
        for steps, ret in r["curve"]:
            print(f"  {steps:>8}  {ret:10.1f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"machine": machine(), "results": results}, f, indent=2)


if __name__ == "__main__":
    main()
