"""Offline preference-based RL on a pbrl run's log: IQL with the MLP ensemble, IQL with the
Preference Transformer, IPL and CPL, over seeds.

    python bench/offline_pbrl.py [--quick] [--env Hopper-v5] [--steps N] [--budget N] [--pairs N]
                                 [--seeds 3] [--updates N] [--methods iql-mlp,iql-pt,ipl,cpl]
                                 [--out DIR] [--json PATH]

1. The data set: one ``pbrl local --method pebble`` run with the oracle teacher (its whole log: every
   transition of every policy version the run went through, and the labels it asked for).
2. More labels, as offline PbRL data sets have them: ``pbrl offline label --teacher oracle --pairs N``
   on uniformly drawn pairs of the log's segments (the run's segment length).
3. ``pbrl offline compare``'s methods on that one log and label set, each over ``--seeds`` seeds:
   true return of the learned policy (mean, 95% bootstrap interval), a random policy's, preference
   accuracy of the reward models on held-out labels and on unqueried segment pairs, wall time.

Everything lands in ``--out`` (default bench/results/offline_pbrl/); a finished stage or method is
not run again, so an interrupted benchmark resumes. Sizes: default Hopper-v5, 20,000 env steps, 200
online labels, 1,000 offline pairs, 5,000 updates per policy, 3 seeds (about 40 minutes on 2 cores); ``--quick``: Pendulum-v1,
6,000 steps, 60 labels, 200 pairs, 1,500 updates, 2 seeds (minutes).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:1] = [REPO]  # the repository root, not bench/ (see bench/_common.py)

from bench._common import machine, report  # noqa: E402

FULL = dict(env="Hopper-v5", steps=20_000, budget=200, pairs=1000, updates=5_000, seeds=3)
QUICK = dict(env="Pendulum-v1", steps=6_000, budget=60, pairs=200, updates=1_500, seeds=2)
QUICK_RUN = ["--set", "local.rounds=6", "--set", "learner.sac.hidden=[128,128]",
             "--set", "learner.sac.batch_size=128", "--set", "learner.sac.learning_starts=1000",
             "--set", "learner.eval_every_steps=3000", "--set", "reward_service.epochs=30"]


def pbrl(*args: str) -> subprocess.CompletedProcess:
    proc = subprocess.run([sys.executable, "-m", "pbrl.cli", *args], cwd=REPO, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"pbrl {' '.join(args)} failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n"
                         f"{proc.stderr[-3000:]}")
    return proc


def stage(out: str, name: str, work) -> dict:
    """``work()``'s result, cached in OUT/NAME.json (an interrupted benchmark resumes)."""
    path = os.path.join(out, name + ".json")
    if os.path.exists(path):
        with open(path) as f:
            return json.load(f)
    result = work()
    with open(path + ".tmp", "w") as f:
        json.dump(result, f, indent=1)
    os.replace(path + ".tmp", path)
    return result


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true")
    for key, kind in (("env", str), ("steps", int), ("budget", int), ("pairs", int), ("updates", int),
                      ("seeds", int)):
        p.add_argument(f"--{key}", type=kind)
    p.add_argument("--methods", default="iql-mlp,iql-pt,ipl,cpl")
    p.add_argument("--out", default=os.path.join(REPO, "bench", "results", "offline_pbrl"))
    p.add_argument("--json")
    args = p.parse_args()
    size = dict(QUICK if args.quick else FULL)
    size.update({k: getattr(args, k) for k in size if getattr(args, k) is not None})
    out = os.path.join(args.out, "quick" if args.quick else "full")
    os.makedirs(out, exist_ok=True)
    run_dir = os.path.join(out, "runs", "data")

    def collect() -> dict:
        if os.path.exists(run_dir):   # an interrupted run: start it again
            import shutil
            shutil.rmtree(run_dir)
        started = time.monotonic()
        pbrl("local", "--runs-dir", os.path.join(out, "runs"), "--run", "data", "--env", size["env"],
             "--steps", str(size["steps"]), "--budget", str(size["budget"]), "--method", "pebble",
             *(QUICK_RUN if args.quick else []))
        return {"wall_s": round(time.monotonic() - started, 1)}

    data = stage(out, "data", collect)
    print(f"data set: pbrl local {size['env']}, {size['steps']:,} env steps, {size['budget']} online labels "
          f"({data['wall_s']:.0f} s)", flush=True)

    def label() -> dict:
        from pbrl.log.reader import LogReader
        with LogReader(run_dir) as log:
            cfg = log.summary().config or {}
        segment = (cfg.get("reward_service") or {}).get("segment_length", 50)
        done = pbrl("offline", "label", run_dir, "--teacher", "oracle", "--pairs", str(size["pairs"]),
                    "--segment", str(segment))
        return {"pairs": size["pairs"], "segment": segment, "output": done.stdout.strip()}

    labeled = stage(out, "labels", label)
    print(labeled["output"], flush=True)

    from offline.compare import MethodResult, compare, table

    results = []
    for method in [m for m in args.methods.split(",") if m]:
        def one(method=method) -> dict:
            [res] = compare(run_dir, [method], size["seeds"], {"updates": size["updates"]},
                            progress=lambda line: print(line, flush=True))
            return res.summary()
        s = stage(out, f"method-{method}", one)
        results.append(MethodResult(method, s["returns"], s["random_returns"], s["seconds"],
                                    s["heldout_accuracies"], s["judged_accuracies"],
                                    [s["test_pairs"]] if s["test_pairs"] is not None else []))
        print(f"{method} done", flush=True)
    print(table(results))
    report({"machine": machine(), "size": size, "data": data, "labels": labeled,
            "results": [r.summary() for r in results]}, args.json)


if __name__ == "__main__":
    main()
