"""pbrl sweep: a grid of ``pbrl local`` runs (settings × seeds), K at a time, resumable; and its report.

    pbrl sweep SWEEP.yaml [--out DIR] [--parallel K]     # runs/sweeps/<name>/<run>/ per run
    pbrl sweep SWEEP.yaml --cluster CLUSTER.yaml         # each run through pbrl launch instead
    pbrl sweep report DIR [--threshold X]                # DIR/report.md and DIR/*.png

A sweep file:

    name: acquisition                # the sweep folder runs/sweeps/<name>; letters, digits, - _ .
                                     # (default: the file's name without .yaml)
    base:                            # a `pbrl local --config` file: a local: section, role sections
      local: {env: Pendulum-v1, steps: 10000, budget: 100}
      reward_service: {epochs: 30}
    grid:                            # SECTION.KEY (as in `pbrl local --set`) -> a list of values;
      reward_service.acquisition: [disagreement, bald]      # the lists are crossed: 2 x 2 settings
      reward_service.retrain: [scratch, finetune]
    settings:                        # optional, besides the grid (or instead of it): named settings,
      sac-true-reward: {local.method: sac}                  # each a mapping of SECTION.KEY -> value
    seeds: 3                         # seeds 0, 1, 2; or a list: [0, 1, 2]. Each goes to local.seed

Each setting over the base is run once per seed. A grid setting is named by its values,
``acquisition=bald,retrain=finetune`` (the last part of each key; the whole key where two keys
end alike); a setting of ``settings:`` by its name; with neither a grid nor settings, the base
alone is the one setting, ``base``. The run id (and folder) is the setting's name with ``=`` as
``-``, ``,`` as ``_`` (and in a value, ``,`` ``:`` and any other character a run id cannot hold as
``-``, brackets dropped), then the seed: ``acquisition-bald_retrain-finetune_seed0``. The sweep
sets ``local.seed``, ``local.run`` and ``local.runs_dir`` itself: a sweep file that sets them is
refused, as is any key ``pbrl local`` would refuse (every run's config is resolved before the
first run starts).

Each run is ``python -m pbrl.cli local --config <run>/sweep-config.yaml --run <run> --runs-dir DIR``
with its output in ``<run>/stdout.txt``, runs in order of seed (every setting's seed 0 first),
``--parallel`` K at a time (default: half the cores, at least 1). ``DIR/sweep-plan.yaml`` lists
the settings and runs (``pbrl sweep report`` reads it).

Resuming: the same command again skips every run whose log shows the learner finished (its last
evaluation, the evaluator's of the learner's final policy, at the run's
``learner.total_env_steps``) and starts the others afresh, an unfinished run's folder first
moved aside to ``<run>.interrupted-N`` (nothing is deleted). A finished run whose
``sweep-config.yaml`` differs from what the sweep file now gives is refused: use another
``--out``. Ctrl-C (or SIGTERM) stops the running runs the way Ctrl-C stops ``pbrl local`` (each
run's roles in order, its log finished), starts no more, and exits with status 130, saying how
many runs finished and the command that resumes.

``--cluster CLUSTER.yaml`` runs each run through ``pbrl launch`` on the cluster file's hosts (one
at a time unless --parallel): each run gets a copy of the cluster file (``<run>/cluster.yaml``)
with the run id, the recorder writing ``<run>/log.mcap`` (so the recorder must run on this host:
a host without ssh or exec) with the run's resolved config (``<run>/config.yaml``) as the log's
metadata, and each role given its section of that config as ``--set KEY=VALUE`` arguments
(every key, so they override the role sections of the cluster file's ``config:``, which the
roles still read for its bus settings such as TLS; the evaluator gets the learner section's
evaluation keys), so a remote host needs no file from here. Actors get ``--seed`` as ``pbrl
local`` gives them. The cluster file says which roles run (an evaluator among them, or no run
has the evaluations that finish it): ``local.teachers`` and ``local.actors`` do not apply. Runs
in parallel would start its router twice on one endpoint: with --parallel above 1 the cluster
file may not have a router role (start one ``pbrl router`` for all runs; run ids keep their keys
apart).

``pbrl sweep report DIR`` reads every finished run's log (pbrl/log/curves.py): the evaluator's
evaluations (``eval_return``: the true return; ``eval_success`` where the env reports success;
env steps) and the labels the reward service held at each (its acks' ``labels_total`` and its
metrics' ``labels``). Per setting, over its seeds: the final return, the area under the curve
(the trapezoid of eval return against env steps divided by the steps' range: the mean return over
the run) and the final success rate, each as mean, 95% percentile-bootstrap interval over seeds
(10,000 resamples, a fixed seed: pbrl/stats.py) and interquartile mean (rliable's); with
``--threshold X`` the labels a run had at its first evaluation with return >= X (never reached:
infinite, in the median too). It prints a markdown table, writes it to DIR/report.md, and plots
the mean curves with their 95% bands: returns_vs_steps.png, returns_vs_labels.png (settings with
labels), success_vs_steps.png (where there is a success rate).
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from deploy.sweep.grammar import load_sweep
from deploy.sweep.report import report
from deploy.sweep.runner import PLAN_FILE, SWEEPS_DIR, SweepRunner, default_parallel
from pbrl import stats
from pbrl.config import ConfigError


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    p = argparse.ArgumentParser(prog="pbrl sweep", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("sweep", help="the sweep file (YAML); `pbrl sweep report DIR` reports on a sweep")
    p.add_argument("--out", help=f"the sweep folder (default {SWEEPS_DIR}/<name>)")
    p.add_argument("--parallel", type=int,
                   help=f"runs at a time (default: half the cores, here {default_parallel()}; "
                        "with --cluster 1)")
    p.add_argument("--cluster", metavar="CLUSTER.yaml",
                   help="run each run through pbrl launch on this cluster file's hosts")
    args = p.parse_args(argv)
    sweep = load_sweep(args.sweep)
    out_dir = Path(args.out) if args.out else SWEEPS_DIR / sweep.name
    parallel = args.parallel or (1 if args.cluster else default_parallel())
    resume = shlex.join(["pbrl", "sweep", *argv])
    return SweepRunner(sweep, out_dir, parallel, args.cluster, resume).run()


def report_main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="pbrl sweep report",
                                description="Per setting over seeds: final return, area under the "
                                            "curve, success rate (mean, bootstrap CI, IQM), labels "
                                            "to a return; a markdown table and PNG curves.")
    p.add_argument("dir", help=f"the sweep folder (the one holding {PLAN_FILE})")
    p.add_argument("--threshold", type=float, metavar="X",
                   help="also report the labels each run had when it first evaluated at >= X")
    p.add_argument("--resamples", type=int, default=stats.DEFAULT_RESAMPLES,
                   help=f"bootstrap resamples (default {stats.DEFAULT_RESAMPLES:,})")
    p.add_argument("--seed", type=int, default=stats.DEFAULT_SEED, help="the bootstrap's rng seed (default 0)")
    args = p.parse_args(argv)
    if args.resamples < 1:
        raise ConfigError(f"--resamples must be at least 1, not {args.resamples}")
    result = report(args.dir, args.threshold, args.resamples, args.seed)
    print(result.markdown)
    print("written: " + ", ".join(str(f) for f in result.files))
    return 0


if __name__ == "__main__":
    sys.exit(main())
