"""The ``pbrl`` command: a table of commands, each the ``main(argv)`` of a role or tool module.

A command hands the rest of its command line to that function, which owns its flags; the module
is imported only when its command runs."""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from pbrl.config import ConfigError

# command -> ("module:function" taking the rest of the command line, one-line help); a two-word
# command is an action of the group named by its first word (GROUPS)
COMMANDS = {
    "router": ("pbrl.bus.router:main", "a zenoh router every other process can connect to"),
    "certs": ("pbrl.security.certs:main", "a run CA and per-role certificates (init, issue, list)"),
    "actor": ("actors.main:main", "step environments and publish trajectory chunks"),
    "learner": ("learner.main:main", "train SAC or PPO on the actors' chunks, publish weights"),
    "evaluator": ("learner.evaluator:main", "evaluate the learner's policies as they are published"),
    "reward-service": ("reward_service.main:main", "ensemble reward model: predictions and queries"),
    "labeler": ("labeler.main:main", "answer preference queries: scripted teachers or a person"),
    "local": ("deploy.local:main", "a whole preference-learning run on this host, one process per role"),
    "launch": ("deploy.launch:main", "start the roles of a cluster file on their hosts and supervise them"),
    "resume": ("deploy.resume:main", "continue a stopped or crashed pbrl local run from its log"),
    "record": ("pbrl.log.recorder:main", "record every message of a run to an MCAP file"),
    "replay": ("pbrl.log.replay:main", "play a recorded run back onto the bus under a new run id"),
    "offline reward": ("offline.reward:main", "refit the reward ensemble from the logged labels"),
    "offline import": ("offline.imports:main",
                       "import a Minari data set as a log, or preference labels into a log"),
    "offline label": ("offline.label:main",
                      "a scripted teacher labels N random segment pairs of a log's steps"),
    "offline policy": ("offline.policy:main",
                       "train a policy offline (IQL, CQL, IPL or CPL) on the logged transitions"),
    "offline compare": ("offline.compare:main",
                        "the offline methods on one log and label set, over seeds: a table"),
    "tensorboard": ("deploy.tensorboard:main",
                    "TensorBoard scalars of a live run (--run) or of a log (FILE)"),
    "report": ("pbrl.log.report:main", "PNG plots and a text summary of a run from its log"),
    "sweep": ("deploy.sweep.main:main", "a grid of pbrl local runs (settings x seeds), resumable"),
    "sweep report": ("deploy.sweep.main:report_main",
                     "per setting over seeds: returns, AUC, success (mean, CI, IQM); PNG curves"),
    "log info": ("pbrl.log.reader:info_main", "topics, message counts, time span, config"),
    "log recover": ("pbrl.log.reader:recover_main",
                    "rewrite a killed recorder's file as a valid indexed one"),
    "state repair": ("reward_service.repair:main", "rewrite a damaged journal with every intact "
                                                   "record, keeping the original beside it"),
}
GROUPS = {
    "offline": "refit the reward model or train a policy from a run's log",
    "log": "inspect or repair MCAP logs",
    "state": "inspect or repair a reward service's state directory",
    "sweep": "run a sweep file's grid of runs (pbrl sweep SWEEP.yaml), or report on one (report DIR)",
}


def build_parser() -> argparse.ArgumentParser:
    """The command list, for ``--help`` and for errors; the commands parse their own flags."""
    parser = argparse.ArgumentParser(prog="pbrl", description=__doc__)
    parser.add_argument("-v", "--verbose", action="store_true", help="log at debug level")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    groups = {}
    for name, (_, text) in COMMANDS.items():
        group, _, action = name.partition(" ")
        if not action and name not in GROUPS:
            sub.add_parser(name, help=text, add_help=False)
            continue
        if group not in groups:
            p = sub.add_parser(group, help=GROUPS[group])
            # a group that is a command too (pbrl sweep FILE) needs no action
            groups[group] = p.add_subparsers(dest="action", required=group not in COMMANDS,
                                             metavar="ACTION")
        if action:
            groups[group].add_parser(action, help=text, add_help=False)
    return parser


def command_of(args: list[str]) -> tuple[str, list[str]] | None:
    """The COMMANDS entry a command line names and the arguments left for it."""
    if len(args) > 1 and f"{args[0]} {args[1]}" in COMMANDS:
        return f"{args[0]} {args[1]}", args[2:]
    if args and args[0] in COMMANDS:
        return args[0], args[1:]
    return None


def main(argv: list[str] | None = None) -> int:
    from pbrl.process import exit_with_supervisor

    exit_with_supervisor()
    argv = sys.argv[1:] if argv is None else argv
    verbose = bool(argv) and argv[0] in ("-v", "--verbose")
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    from pbrl.log.reader import LogError
    from pbrl.bus.schema import MessageError

    rest = argv[1:] if verbose else argv
    found = command_of(rest)
    if found is None:
        parser = build_parser()
        parser.parse_args(argv)   # prints the help or the error, and exits
        parser.error("give a command")
    name, args = found
    module, function = COMMANDS[name][0].split(":")
    try:
        return getattr(importlib.import_module(module), function)(args)
    except (ConfigError, LogError, MessageError) as exc:
        print(f"pbrl {name.split()[0]}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
