"""The field's methods side by side: true return against env steps and labels, several seeds.

    python bench/methods.py [--quick] [--envs HalfCheetah-v5 ...] [--methods sac pebble ...]
                            [--steps N] [--budget N] [--seeds N] [--out DIR] [--json PATH]

Each (env, method, seed) is one ``pbrl local --method METHOD`` run with an oracle teacher; the
method ``zero-label`` is PEBBLE's preset with an untrained reward model (``--reward untrained``):
the control that shows what the labels bought. Runs go to ``--out`` (default
bench/results/methods/) and a finished run is not run again, so an interrupted sweep resumes
where it stopped. Prints, per env and method, the final and area-under-curve true return (mean
and a 95% t-interval over seeds), how far the final return got from the zero-label control to
SAC on the true reward (0: no better than no labels, 1: as good as the true reward), writes them with ``--json`` and plots the curves against env
steps and against labels (``methods-<env>.png`` in the output folder).

Sizes: default HalfCheetah-v5 and Walker2d-v5 (fixed horizon: ``pbrl/Walker2d-fixed-v5``),
100,000 env steps, 1,000 labels, 3 seeds (about 2 days on 2 cores); ``--quick``: the default
``pbrl local`` run's size, Pendulum-v1, 10,000 steps, 100 labels, 2 seeds (about 30 minutes).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:1] = [REPO]  # the repository root, not bench/ (see bench/_common.py)

from bench._common import machine  # noqa: E402
from pbrl.bus import topics as T  # noqa: E402
from pbrl.log.reader import LogReader  # noqa: E402

METHODS = ["sac", "zero-label", "prefppo", "pebble-nopretrain", "pebble", "rune", "qpa", "surf", "rime"]
DEFAULT_METHODS = METHODS[:7]  # the policy-side methods; surf and rime on request
# two-sided 95% Student t quantiles by degrees of freedom
T95 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262}


def curve(log_path: str) -> list[dict]:
    """One point per evaluation: env steps, true return, r̂'s return, labels given by then."""
    points: dict[int, dict] = {}
    labels = 0
    with LogReader(log_path) as log:
        for m in log.messages([T.metrics_key(role) for role in ("evaluator", "learner", "reward-service")]):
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


def interval(values: list[float]) -> tuple[float, float]:
    """Mean and the half-width of its 95% t-interval (nan for one value)."""
    mean = statistics.fmean(values)
    if len(values) < 2:
        return mean, float("nan")
    half = T95.get(len(values) - 1, 1.96) * statistics.stdev(values) / math.sqrt(len(values))
    return mean, half


def area(points: list[dict]) -> float:
    """Mean true return over the run: the trapezoid area under return(env steps) / steps."""
    if len(points) < 2:
        return points[0]["eval_return"] if points else float("nan")
    total = sum((b["env_steps"] - a["env_steps"]) * (a["eval_return"] + b["eval_return"]) / 2
                for a, b in zip(points, points[1:]))
    return total / (points[-1]["env_steps"] - points[0]["env_steps"])


def run_one(out: str, env: str, method: str, seed: int, steps: int, budget: int, teacher: str = "oracle") -> dict:
    name = f"{env.replace('/', '_')}-{method}-{steps}steps-{budget}labels-s{seed}"
    local_args = []
    if teacher != "oracle":  # e.g. mistake:0.3, a teacher wrong 30% of the time
        kind, _, eps = teacher.partition(":")
        name += f"-{kind}{eps}"
        local_args += ["--teacher", kind] + (["--set", f"labeler.epsilon={eps}"] if eps else [])
    result_path = os.path.join(out, name + ".json")
    if os.path.exists(result_path):
        with open(result_path) as f:
            return json.load(f)
    run_dir = os.path.join(out, "runs", name)
    if os.path.exists(run_dir):  # an interrupted run: start it again
        import shutil
        shutil.rmtree(run_dir)
    args = ["--env", env, "--steps", str(steps), "--budget", str(budget), "--seed", str(seed),
            "--method", "pebble" if method == "zero-label" else method, *local_args]
    if method == "zero-label":
        args += ["--reward", "untrained"]
    started = time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "pbrl.cli", "local", "--runs-dir", os.path.join(out, "runs"),
                           "--run", name, *args], cwd=REPO, capture_output=True, text=True)
    wall = time.monotonic() - started
    if proc.returncode != 0:
        raise SystemExit(f"pbrl local {' '.join(args)} failed ({proc.returncode}):\n{proc.stdout[-3000:]}"
                         f"\n{proc.stderr[-3000:]}")
    points = curve(run_dir)
    result = {"env": env, "method": method, "seed": seed, "steps": steps, "budget": budget, "teacher": teacher,
              "wall_s": round(wall, 1), "final_return": points[-1]["eval_return"],
              "auc_return": round(area(points), 1), "curve": points}
    with open(result_path, "w") as f:
        json.dump(result, f, indent=2)
    return result


def plot(env: str, results: list[dict], path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (by_steps, by_labels) = plt.subplots(1, 2, figsize=(11, 4))
    for method in METHODS:
        runs = [r for r in results if r["method"] == method]
        if not runs:
            continue
        n = min(len(r["curve"]) for r in runs)
        steps = [runs[0]["curve"][i]["env_steps"] for i in range(n)]
        mean = [statistics.fmean(r["curve"][i]["eval_return"] for r in runs) for i in range(n)]
        line, = by_steps.plot(steps, mean, label=method)
        if method not in ("sac", "zero-label"):
            labels = [statistics.fmean(r["curve"][i]["labels"] for r in runs) for i in range(n)]
            by_labels.plot(labels, mean, label=method, color=line.get_color())
    by_steps.set(xlabel="env steps", ylabel="true return (mean over seeds)", title=env)
    by_labels.set(xlabel="labels given", title=f"{env}: return against labels")
    by_steps.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="Pendulum-v1, 10,000 steps, 100 labels, 2 seeds")
    p.add_argument("--envs", nargs="+")
    p.add_argument("--methods", nargs="+", choices=METHODS)
    p.add_argument("--steps", type=int)
    p.add_argument("--budget", type=int)
    p.add_argument("--seeds", type=int)
    p.add_argument("--teacher", default="oracle", help="oracle (default), or e.g. mistake:0.3")
    p.add_argument("--out", default=os.path.join(REPO, "bench", "results", "methods"))
    p.add_argument("--json", help="also write the table to this file")
    args = p.parse_args()
    quick = {"envs": ["Pendulum-v1"], "steps": 10_000, "budget": 100, "seeds": 2}
    full = {"envs": ["HalfCheetah-v5", "pbrl/Walker2d-fixed-v5"], "steps": 100_000, "budget": 1000, "seeds": 3}
    size = quick if args.quick else full
    envs = args.envs or size["envs"]
    steps, budget, seeds = args.steps or size["steps"], args.budget or size["budget"], args.seeds or size["seeds"]
    methods = args.methods or DEFAULT_METHODS
    os.makedirs(args.out, exist_ok=True)
    started = time.monotonic()
    table = []
    for env in envs:
        results = [run_one(args.out, env, m, seed, steps, budget, args.teacher)
                   for m in methods for seed in range(seeds)]
        print(f"\n{env}: {steps:,} env steps, {budget:,} labels ({args.teacher} teacher), {seeds} seeds ({machine()})")
        finals = {m: statistics.fmean(r["final_return"] for r in results if r["method"] == m) for m in methods}
        zero, true = finals.get("zero-label"), finals.get("sac")
        print(f"{'method':>18} {'final return':>22} {'area under curve':>22} {'of the way':>11} {'wall s':>8}")
        for m in methods:
            runs = [r for r in results if r["method"] == m]
            final, final_ci = interval([r["final_return"] for r in runs])
            auc, auc_ci = interval([r["auc_return"] for r in runs])
            wall = statistics.fmean(r["wall_s"] for r in runs)
            # how far the final return got from the zero-label control to SAC on the true reward
            share = (final - zero) / (true - zero) if zero is not None and true is not None and true != zero else None
            print(f"{m:>18} {final:>12,.1f} ± {final_ci:<7,.1f} {auc:>12,.1f} ± {auc_ci:<7,.1f} "
                  f"{'-' if share is None else f'{share:.2f}':>11} {wall:>8,.0f}")
            table.append({"env": env, "method": m, "seeds": len(runs), "final_mean": round(final, 1),
                          "final_ci95": round(final_ci, 1), "auc_mean": round(auc, 1),
                          "auc_ci95": round(auc_ci, 1), "share_zero_to_true": None if share is None else round(share, 3),
                          "wall_s_mean": round(wall, 1), "finals": [r["final_return"] for r in runs]})
        png = os.path.join(args.out, f"methods-{env.replace('/', '_')}.png")
        plot(env, results, png)
        print(f"plot: {png}")
    print(f"wall {time.monotonic() - started:,.0f} s")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"machine": machine(), "steps": steps, "budget": budget, "rows": table}, f, indent=2)


if __name__ == "__main__":
    main()
