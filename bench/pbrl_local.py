"""The default `pbrl local` run against SAC on the true reward for the same env and steps.

    python bench/pbrl_local.py [--json PATH] [-- PBRL_LOCAL_ARGS...]

Runs `pbrl local` twice with the same arguments (default: none, i.e. the README's default run):
once as given (rewards learned from the scripted teacher's preferences), once with
``--reward env`` (the environment's own reward, no reward service, no labels). Reads both MCAP logs
and prints the true-return curve against env steps (and, for the preference run, against labels
given), the final return and the wall time of each.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:1] = [REPO]  # the repository root, not bench/ (see bench/_common.py)

from bench._common import machine, report  # noqa: E402
from pbrl.logfile import LogReader  # noqa: E402


def curve(log_path: str) -> list[dict]:
    """One point per evaluation: env steps, true return, r̂'s return, labels given by then."""
    points: dict[int, dict] = {}
    labels = 0
    with LogReader(log_path) as log:
        for m in log.messages(["metrics/learner", "metrics/reward-service"]):
            values = m.msg.values
            if m.msg.role == "reward-service":
                labels = int(values.get("labels", labels))
            elif "eval_env_steps" in values:
                steps = int(values["eval_env_steps"])
                points.setdefault(steps, {
                    "env_steps": steps, "eval_return": round(values["eval_return"], 1),
                    "predicted_return": round(values["eval_predicted_return"], 1)
                    if "eval_predicted_return" in values else None,
                    "labels": labels})
    return [points[k] for k in sorted(points)]


def run_local(name: str, runs_dir: str, args: list[str]) -> dict:
    started = time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "pbrl.cli", "local", "--runs-dir", runs_dir,
                           "--run", name, *args], cwd=REPO, capture_output=True, text=True)
    wall = time.monotonic() - started
    if proc.returncode != 0:
        raise SystemExit(f"pbrl local {' '.join(args)} failed ({proc.returncode}):\n{proc.stdout[-3000:]}"
                         f"\n{proc.stderr[-3000:]}")
    points = curve(os.path.join(runs_dir, name, "log.mcap"))
    return {"wall_s": round(wall, 1), "curve": points, "final_return": points[-1]["eval_return"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", help="also write the figures to this file")
    parser.add_argument("local_args", nargs="*", help="arguments for pbrl local (after --)")
    args = parser.parse_args()
    runs_dir = tempfile.mkdtemp(prefix="pbrl-bench-local-")
    pref = run_local("preferences", runs_dir, args.local_args)
    true = run_local("true-reward", runs_dir, [*args.local_args, "--reward", "env"])
    print(f"pbrl local {' '.join(args.local_args) or '(defaults)'} on {machine()}")
    print(f"{'env steps':>10} {'labels':>7} {'return (prefs)':>15} {'r̂ return':>10} {'return (true r)':>16}")
    true_at = {p["env_steps"]: p["eval_return"] for p in true["curve"]}
    for p in pref["curve"]:
        print(f"{p['env_steps']:>10,} {p['labels']:>7} {p['eval_return']:>15,.1f} "
              f"{p['predicted_return'] if p['predicted_return'] is not None else '-':>10} "
              f"{true_at.get(p['env_steps'], float('nan')):>16,.1f}")
    report({
        "machine": machine(),
        "local_args": " ".join(args.local_args),
        "preferences_final_return": pref["final_return"],
        "preferences_wall_s": pref["wall_s"],
        "preferences_labels": pref["curve"][-1]["labels"],
        "true_reward_final_return": true["final_return"],
        "true_reward_wall_s": true["wall_s"],
        "final_return_ratio": round(pref["final_return"] / true["final_return"], 3)
        if true["final_return"] else None,
        "preferences_curve": pref["curve"],
        "true_reward_curve": true["curve"],
    }, args.json)


if __name__ == "__main__":
    main()
