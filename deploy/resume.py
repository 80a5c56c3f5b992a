"""pbrl resume: continue a `pbrl local` run that was stopped or crashed, from its log.

    pbrl resume runs/RUN/log.mcap [--run NEW_RUN] [--steps N]

A new run (default id <old run>-resumed) with the old run's config, where
- the reward service starts from the logged queries and labels (``--resume-from LOG``: it writes
  its new state folder from the log, see reward_service/resume.py), so the label count and the
  budget carry over and model versions keep counting;
- the learner starts from the last logged policy weights with every logged transition in its
  replay buffer, and trains to the old run's total env steps (or N more with --steps);
- the new log's metadata (pbrl.resumed_from) names the old log and its run id.

A log whose recorder was killed must be recovered first (pbrl log recover).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import asdict
from pathlib import Path

from deploy.local import LocalConfig, run_local
from deploy.roles import config_sections
from deploy.run_rules import policy_file
from pbrl.bus import topics as T
from pbrl.config import ConfigError, from_dict
from pbrl.log.reader import LogReader


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="pbrl resume", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("file", help="the run folder (or its log file) of the run to continue")
    p.add_argument("--run", help="the new run's id (default <old run>-resumed)")
    p.add_argument("--runs-dir", help="where the new run folder goes (default: the old run's)")
    p.add_argument("--steps", type=int, help="train this many more env steps (default: up to the old total)")
    args = p.parse_args(argv)
    with LogReader(args.file) as log:
        summary = log.summary()
        env_steps = sum(m.msg.obs.shape[0] for m in log.messages([T.TRAJ_ALL]))
    config = summary.config or {}
    if "local" not in config:
        raise ConfigError(f"{args.file} holds no pbrl local config (pbrl.config metadata): only a run "
                          "started by pbrl local can be resumed this way")
    local = from_dict(LocalConfig, config["local"], "local")
    local.run = args.run or f"{summary.run_id}-resumed"
    local.runs_dir = args.runs_dir or local.runs_dir
    local.port = 0
    sections = {name: asdict(from_dict(cls, config.get(name) or {}, name))
                for name, cls in config_sections().items()}
    run_dir = Path(local.runs_dir) / local.run
    old_log = str(Path(args.file).resolve())
    learner = sections["learner"]
    learner["resume_from"] = old_log
    if args.steps:
        learner["total_env_steps"] = env_steps + args.steps
        sections["reward_service"]["schedule_steps"] = env_steps + args.steps
    learner["save_weights"] = str(policy_file(run_dir))
    sections["actor"]["seed_steps"] = 0    # the policy has learned already: no random warm-up
    print(f"resuming run {summary.run_id} ({env_steps:,} logged env steps) as {local.run}", flush=True)
    return run_local(local, sections, {"recorder": ["--resumed-from", old_log],
                                       "reward-service": ["--resume-from", old_log]})


if __name__ == "__main__":
    sys.exit(main())
