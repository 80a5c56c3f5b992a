"""The active-reward-modelling thesis's experiments, read from their sweeps: labels needed per
acquisition function, and whether active selection beats uniform.

    python bench/thesis.py cartpole [--run] [--quick] [--out DIR]    # experiments/thesis_cartpole.yaml
    python bench/thesis.py lava [--run] [--quick] [--out DIR]        # experiments/thesis_lava_gridworld.yaml
    python bench/thesis.py repeated [--run] [--quick] [--out DIR]    # experiments/repeated_cartpole.yaml

``--run`` first runs (or resumes) the sweep with ``pbrl sweep`` (a finished run is not rerun);
without it the script reads what the sweep folder (default runs/sweeps/<name>) holds.
``--quick`` runs 2 seeds instead of the file's.

cartpole: labels arrive one per 512 env steps while PPO trains; a run's labels to solve are the
labels the reward service held at its first evaluation (10 episodes) with mean return >= 475
after training began (the initial policy's evaluation does not count).
Prints, per acquisition function and for the zero-label control (an untrained reward model:
CartPole's termination rewards any reward positive while upright), how many seeds solved, the
median over seeds (never solved counts as infinite) and each seed's count. The goal: a median
of <= 20 (the thesis needed about 30 with random acquisition).

lava: labels at the first evaluation with return > 0.95 (the thesis's solved; never: infinite)
and, because short runs may never solve, the labels that were informative: answers other than
"equal", which on this gridworld's single-step clips means a pair with a goal or lava step in
it. Prints per setting the mean with a 95% bootstrap interval over seeds, and each active
function against uniform: the difference of means with its 95% bootstrap interval (an interval
that excludes 0 is a measured difference).

repeated: Repeated CartPole, 50 copies of one pair among the 50 candidates of every acquisition:
how often each function asked the pair again after its first label (the reward service's
repeat_pair/* metrics), with a 95% bootstrap interval, and BALD against uniform.
"""

from __future__ import annotations

import argparse
import math
import os
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import yaml

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:1] = [REPO]  # the repository root, not bench/ (see bench/_common.py)

from bench._common import machine  # noqa: E402
from deploy.sweep.runner import read_plan  # noqa: E402
from pbrl.bus import schema as S  # noqa: E402
from pbrl.bus import topics as T  # noqa: E402
from pbrl import stats  # noqa: E402
from pbrl.log.curves import read_run, run_finished  # noqa: E402
from pbrl.log.reader import LogReader  # noqa: E402

CONTROL = "zero-label"   # the sweeps' setting with an untrained reward model and no labels
EXPERIMENTS = {"cartpole": ("thesis_cartpole", 475.0), "lava": ("thesis_lava_gridworld", 0.95),
               "repeated": ("repeated_cartpole", 475.0)}


def run_sweep(name: str, out: Path, quick: bool) -> None:
    path = Path(f"{REPO}/experiments/{name}.yaml")
    if quick:   # the same sweep with 2 seeds, in a file beside its folder
        values = yaml.safe_load(path.read_text())
        values.update(name=f"{name}-quick", seeds=2)
        out.mkdir(parents=True, exist_ok=True)
        path = out.parent / f"{out.name}.sweep.yaml"
        path.write_text(yaml.safe_dump(values, sort_keys=False))
    args = [sys.executable, "-m", "pbrl.cli", "sweep", str(path), "--out", str(out)]
    started = time.monotonic()
    subprocess.run(args, cwd=REPO, check=True)
    print(f"sweep {name}: {time.monotonic() - started:.0f} s", flush=True)


def finished_runs(out: Path):
    """(setting name, seed, run folder, RunCurve) of every finished run of the sweep."""
    plan = read_plan(out)
    for entry in plan["runs"]:
        run_dir = out / entry["run"]
        if run_finished(run_dir):   # not a run still recording, or one stopped early
            yield entry["setting"], int(entry["seed"]), run_dir, read_run(run_dir)


def labels_to_solve(curve, threshold: float, strictly: bool = False) -> float:
    """Labels held at the first evaluation after training began that solves (inf: none does).
    The evaluation of the initial policy does not count: a randomly initialised deterministic
    policy sometimes balances CartPole for 500 steps (seed 4 of the thesis_cartpole sweep)."""
    return next((labels for steps, r, labels in zip(curve.steps, curve.returns, curve.labels)
                 if steps > 0 and (r > threshold if strictly else r >= threshold)), math.inf)


def cartpole(out: Path, threshold: float) -> None:
    by_setting: dict[str, dict[int, float]] = defaultdict(dict)
    budget = 0
    for setting, seed, _, curve in finished_runs(out):
        by_setting[setting][seed] = labels_to_solve(curve, threshold)
        budget = max([budget, *curve.labels])
    print(f"\nlabels to solve CartPole-v1 (the labels held at the first evaluation with mean "
          f"return >= {threshold:g}; never: >{budget})")
    print(f"{'setting':>16}  {'seeds':>5}  {'solved':>6}  {'median':>7}  per seed")
    for setting, per_seed in sorted(by_setting.items()):
        values = [per_seed[s] for s in sorted(per_seed)]
        median = float(stats.np.median(values))
        shown = f">{budget}" if math.isinf(median) else f"{median:g}"
        print(f"{setting.replace('acquisition=', ''):>16}  {len(values):>5}  {sum(math.isfinite(v) for v in values):>6}  "
              f"{shown:>7}  " + " ".join(f"s{s}:{'never' if math.isinf(v) else int(v)}"
                                         for s, v in sorted(per_seed.items())))


def informative_labels(run_dir: Path) -> int:
    with LogReader(run_dir) as log:
        return sum(1 for m in log.messages([T.LABELS_ALL])
                   if m.msg is not None and m.msg.choice in (S.Choice.LEFT, S.Choice.RIGHT))


def lava(out: Path, threshold: float) -> None:
    by_setting: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    for setting, seed, run_dir, curve in finished_runs(out):
        reached = labels_to_solve(curve, threshold, strictly=True)
        by_setting[setting]["labels_to_solve"].append(reached)
        by_setting[setting]["informative"].append(informative_labels(run_dir))
        by_setting[setting]["final"].append(curve.final_return)
    print(f"\nlava gridworld: labels to solve (eval return > {threshold:g}; inf: never) and "
          "informative labels (answers other than equal), over seeds")
    print(f"{'setting':>16}  {'seeds':>5}  {'solved':>6}  {'median to solve':>15}  "
          f"{'informative labels: mean [95% CI]':>34}")
    for setting, values in sorted(by_setting.items()):
        solve = values["labels_to_solve"]
        informative = values["informative"]
        low, high = stats.bootstrap_ci(informative)
        print(f"{setting:>16}  {len(solve):>5}  {sum(math.isfinite(v) for v in solve):>6}  "
              f"{float(stats.np.median(solve)):>15g}  "
              f"{stats.mean(informative):>14.1f} [{low:.1f}, {high:.1f}]")
    if "uniform" in by_setting:
        base = by_setting["uniform"]["informative"]
        print("\ninformative labels, active minus uniform: difference of means [95% bootstrap CI]")
        for setting, values in sorted(by_setting.items()):
            if setting in ("uniform", CONTROL):
                continue
            low, high = stats.bootstrap_difference_ci(values["informative"], base)
            verdict = "more" if low > 0 else "fewer" if high < 0 else "not distinguishable"
            print(f"{setting:>16}  {stats.mean(values['informative']) - stats.mean(base):+6.1f} "
                  f"[{low:+.1f}, {high:+.1f}]  {verdict}")


def repeat_pair_counts(run_dir: Path) -> dict[str, float]:
    """The reward service's last repeat_pair/* metrics: how often it asked the duplicated pair."""
    last: dict[str, float] = {}
    with LogReader(run_dir) as log:
        for m in log.messages([T.metrics_key("reward-service")]):
            if m.msg is not None and "repeat_pair/asked" in m.msg.values:
                last = {k: v for k, v in m.msg.values.items() if k.startswith("repeat_pair/")}
    return last


def repeated(out: Path, threshold: float) -> None:
    by_setting: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    for setting, _, run_dir, curve in finished_runs(out):
        counts = repeat_pair_counts(run_dir)
        values = by_setting[setting.replace("acquisition=", "")]
        values["asked_again"].append(counts.get("repeat_pair/asked_again", math.nan))
        values["fraction"].append(counts.get("repeat_pair/fraction", math.nan))
        values["final"].append(curve.final_return)
        values["to_solve"].append(labels_to_solve(curve, threshold))
    print("\nRepeated CartPole: the duplicated pair asked again after its first label (of 40 "
          "queries), over seeds")
    print(f"{'setting':>10}  {'seeds':>5}  {'asked again: mean [95% CI]':>28}  {'share of queries':>16}  "
          f"{'final return':>12}  solved")
    for setting, values in sorted(by_setting.items()):
        low, high = stats.bootstrap_ci(values["asked_again"])
        print(f"{setting:>10}  {len(values['final']):>5}  {stats.mean(values['asked_again']):>14.1f} "
              f"[{low:.1f}, {high:.1f}]  {stats.mean(values['fraction']):>16.2f}  "
              f"{stats.mean(values['final']):>12.1f}  {sum(math.isfinite(v) for v in values['to_solve'])}")
    if {"uniform", "bald"} <= set(by_setting):
        low, high = stats.bootstrap_difference_ci(by_setting["bald"]["asked_again"],
                                                  by_setting["uniform"]["asked_again"])
        print(f"bald minus uniform, asked again: [{low:+.1f}, {high:+.1f}] (95% bootstrap CI)")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("experiment", choices=sorted(EXPERIMENTS))
    p.add_argument("--run", action="store_true", help="run or resume the sweep first")
    p.add_argument("--quick", action="store_true", help="with --run: 2 seeds")
    p.add_argument("--out", help="the sweep folder (default runs/sweeps/<name>)")
    args = p.parse_args()
    name, threshold = EXPERIMENTS[args.experiment]
    out = Path(args.out or f"{REPO}/runs/sweeps/{name}")
    print(machine())
    if args.run:
        run_sweep(name, out, args.quick)
    {"cartpole": cartpole, "lava": lava, "repeated": repeated}[args.experiment](out, threshold)
    return 0


if __name__ == "__main__":
    sys.exit(main())
