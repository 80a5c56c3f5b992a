"""Reward learning measured offline: plain Bradley-Terry, SURF and RIME on one logged run.

    python bench/reward_methods.py RUN_DIR_OR_LOG [--labels 25 50 100 200 400] [--seeds 3]
                                   [--methods bt surf rime] [--teachers oracle mistake:0.1 mistake:0.3]
                                   [--quick] [--json PATH] [--plot PATH]

The log is the data set (a run with many queries over a large pool, e.g. ``pbrl local --env
HalfCheetah-v5 --method prefppo --steps 50000 --budget 400 --set
reward_service.acquisition=uniform``). For each teacher the logged queries are answered again
(``offline.label.relabel_log``, as ``pbrl offline reward --teacher`` does), then for each method,
label count N (the N most recent labels, none held out) and seed the ensemble is refit with the
run's reward_service settings plus the method's switches (``offline.reward.refit``) and
scored on pairs of logged segments that no query used, judged by the env reward, and by Pearson r
of r̂ with the env reward over logged steps. Prints mean and 95% t-interval over seeds, writes the
rows with --json and plots accuracy against labels per method and teacher. ``--quick``: labels
25/50/100, 2 seeds, teachers oracle and mistake:0.3.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:1] = [REPO]

import json  # noqa: E402

from bench._common import machine  # noqa: E402
from bench.methods import interval  # noqa: E402
from labeler.config import LabelerConfig  # noqa: E402
from offline.label import relabel_log  # noqa: E402
from pbrl.config import from_dict  # noqa: E402
from offline.reward import refit, service_config  # noqa: E402

METHODS = {
    "bt": {},
    "surf": {"surf": True, "surf_ratio": 4, "surf_tau": 0.99, "crop_min": 40, "crop_max": 50},
    "rime": {"rime": True},
    "rime-warm": {"rime": True, "rime_warm_start_steps": 300},   # with RIME's warm start
}


def teacher_config(spec: str, seed: int) -> LabelerConfig:
    name, _, eps = spec.partition(":")
    values = {"teacher": name, "seed": seed}
    if eps:
        values["epsilon"] = float(eps)
    return from_dict(LabelerConfig, values, "labeler")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("log")
    p.add_argument("--labels", type=int, nargs="+")
    p.add_argument("--seeds", type=int)
    p.add_argument("--methods", nargs="+", choices=sorted(METHODS), default=["bt", "surf", "rime"])
    p.add_argument("--teachers", nargs="+")
    p.add_argument("--quick", action="store_true")
    p.add_argument("--json")
    p.add_argument("--plot")
    args = p.parse_args()
    labels = args.labels or ([25, 50, 100] if args.quick else [25, 50, 100, 200, 400])
    seeds = args.seeds or (2 if args.quick else 3)
    teachers = args.teachers or (["oracle", "mistake:0.3"] if args.quick else ["oracle", "mistake:0.1", "mistake:0.3"])
    started = time.monotonic()
    rows = []
    for teacher in teachers:
        answers = {seed: relabel_log(args.log, teacher_config(teacher, seed)) for seed in range(seeds)}
        for method in args.methods:
            for n in labels:
                acc, corr = [], []
                for seed in range(seeds):
                    cfg = service_config(args.log, {**METHODS[method], "max_labels": n, "heldout_fraction": 0.0,
                                                    "seed": seed})
                    result = refit(args.log, cfg, answers[seed])
                    acc.append(result.judged_accuracy)
                    corr.append(result.env_agreement)
                (a, a_ci), (r, r_ci) = interval(acc), interval(corr)
                rows.append({"teacher": teacher, "method": method, "labels": n, "seeds": seeds,
                             "accuracy": round(a, 4), "accuracy_ci95": round(a_ci, 4), "pearson_r": round(r, 4),
                             "pearson_r_ci95": round(r_ci, 4), "test_pairs": result.test_pairs,
                             "test_segments": result.test_segments})
                print(f"{teacher:>12} {method:>5} {n:>4} labels: accuracy {a:.3f} ± {a_ci:.3f}, "
                      f"r {r:.3f} ± {r_ci:.3f}  ({result.test_pairs:,} test pairs of {result.test_segments:,} "
                      f"unqueried segments)", flush=True)
    wall = time.monotonic() - started
    print(f"wall {wall:,.0f} s on {machine()}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"log": args.log, "machine": machine(), "wall_s": round(wall, 1), "rows": rows}, f, indent=2)
    if args.plot:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, len(teachers), figsize=(4.5 * len(teachers), 3.8), squeeze=False)
        for ax, teacher in zip(axes[0], teachers):
            for method in args.methods:
                pts = [r for r in rows if r["teacher"] == teacher and r["method"] == method]
                ax.errorbar([r["labels"] for r in pts], [r["accuracy"] for r in pts],
                            yerr=[r["accuracy_ci95"] for r in pts], label=method, capsize=3)
            ax.set(xscale="log", xlabel="labels", ylabel="test accuracy", title=teacher)
            ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(args.plot, dpi=100)


if __name__ == "__main__":
    main()
