"""pbrl resume: continue a `pbrl local` run that was stopped or crashed, from its log.

    pbrl resume runs/RUN/log.mcap [--run NEW_RUN] [--steps N]

A new run (default id <old run>-resumed) with the old run's config, where
- the reward service starts from the logged queries and labels (its state folder is written from
  the log: every issued query, every accepted label, the last model version), so the label count
  and the budget carry over and model versions keep counting;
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

from deploy.local import ROLE_SECTIONS, LocalConfig, run_local
from pbrl.config import ConfigError, from_dict
from pbrl.logfile import LogReader
from pbrl.schema import encode
from reward_service.offline import read_labels
from reward_service.store import LABEL, QUERY, StateStore


def seed_reward_state(log_path: str, state_dir: Path, env_steps: int) -> int:
    """Write the reward service's state folder from a log; returns the labels carried over."""
    logged = read_labels(log_path)
    store = StateStore(state_dir)
    try:
        records = [(QUERY, encode(q)) for q in logged.queries.values()]
        records += [(LABEL, encode(label)) for label in logged.label_msgs.values()]
        store.append(records, sync=True)
        if logged.online is not None:
            store.save_model(encode(logged.online.to_snapshot()))
        store.save_env_steps(env_steps)
    finally:
        store.close()
    return len(logged.label_msgs)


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
        env_steps = sum(m.msg.obs.shape[0] for m in log.messages(["traj/*"]))
    config = summary.config or {}
    if "local" not in config:
        raise ConfigError(f"{args.file} holds no pbrl local config (pbrl.config metadata): only a run "
                          "started by pbrl local can be resumed this way")
    local = from_dict(LocalConfig, config["local"], "local")
    local.run = args.run or f"{summary.run_id}-resumed"
    local.runs_dir = args.runs_dir or local.runs_dir
    local.port = 0
    sections = {name: asdict(from_dict(cls, config.get(name) or {}, name)) for name, cls in ROLE_SECTIONS.items()}
    run_dir = Path(local.runs_dir) / local.run
    learner = sections["learner"]
    learner["resume_from"] = str(Path(args.file).resolve())
    if args.steps:
        learner["total_env_steps"] = env_steps + args.steps
    learner["save_weights"] = str(run_dir / "policy_final.pb")
    sections["actor"]["seed_steps"] = 0    # the policy has learned already: no random warm-up
    carried = {}

    def prepare(folder: Path) -> None:
        if learner["reward"] == "model":
            carried["labels"] = seed_reward_state(args.file, folder / "state" / "reward-service", env_steps)

    print(f"resuming run {summary.run_id} ({env_steps:,} logged env steps) as {local.run}", flush=True)
    return run_local(local, sections, ["--resumed-from", str(Path(args.file).resolve())], prepare)


if __name__ == "__main__":
    sys.exit(main())
