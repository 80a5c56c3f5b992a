"""The ``pbrl`` command. Roles are imported only when their command runs.

A role command (``pbrl actor ...``) hands the rest of the command line to that role's
``main(argv)``, so the role owns its own flags and nothing here imports it otherwise."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading

from pbrl.config import DEFAULT_ROUTER, ConfigError, add_bus_arguments, bus_config_from_args


def _router(args: argparse.Namespace) -> int:
    from pbrl.bus import open_session

    cfg = bus_config_from_args(
        args, mode="router", defaults={"listen": [DEFAULT_ROUTER], "connect": []}
    )
    session = open_session(cfg)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    print(f"pbrl router listening on {', '.join(cfg.listen) or '(nothing)'}", flush=True)
    while not stop.wait(0.2):
        pass
    session.close()
    return 0


def _record(args: argparse.Namespace) -> int:
    from pbrl.config import load_yaml
    from pbrl.recorder import run_recorder

    cfg = bus_config_from_args(args)
    run_config = load_yaml(args.run_config) if args.run_config else None
    run_recorder(cfg, args.run, args.out, process_id=args.id, run_config=run_config,
                 flush_interval_s=args.flush_interval)
    return 0


def _log_info(args: argparse.Namespace) -> int:
    from pbrl.logfile import LogReader, format_info

    with LogReader(args.file) as log:
        print(format_info(log.summary()))
    return 0


def _log_recover(args: argparse.Namespace) -> int:
    from pbrl.logfile import recover

    report = recover(args.file, args.out)
    print(
        f"recovered {report.messages} messages in {report.chunks} chunks "
        f"and {report.metadata} metadata records into {args.out}; reading stopped at: "
        f"{report.stopped_by}"
    )
    return 0


# command -> (module with main(argv) -> int, one-line help)
ROLE_COMMANDS = {
    "actor": ("actors.main", "step environments and publish trajectory chunks"),
    "learner": ("learner.main", "train SAC or PPO on the actors' chunks, publish weights"),
    "reward-service": ("reward_service.main", "ensemble reward model: predictions and queries"),
    "labeler": ("labeler.main", "answer preference queries: scripted teachers or a person"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="pbrl", description=__doc__)
    parser.add_argument("-v", "--verbose", action="store_true", help="log at debug level")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("router", help="a zenoh router every other process can connect to")
    add_bus_arguments(p)
    p.set_defaults(func=_router)

    for name, (_, text) in ROLE_COMMANDS.items():
        sub.add_parser(name, help=text, add_help=False)

    p = sub.add_parser("record", help="record every message of a run to an MCAP file")
    add_bus_arguments(p)
    p.add_argument("--run", required=True, help="run id")
    p.add_argument("--out", required=True, help="MCAP file to write")
    p.add_argument("--id", default="recorder", help="this process's id (default recorder)")
    p.add_argument("--run-config", help="YAML file of the run's config, stored as MCAP metadata")
    p.add_argument("--flush-interval", type=float, default=0.5,
                   help="close an open chunk after this many seconds (default 0.5)")
    p.set_defaults(func=_record)

    p = sub.add_parser("log", help="inspect or repair MCAP logs")
    log_sub = p.add_subparsers(dest="log_command", required=True, metavar="ACTION")
    q = log_sub.add_parser("info", help="topics, message counts, time span, config")
    q.add_argument("file")
    q.set_defaults(func=_log_info)
    q = log_sub.add_parser("recover", help="rewrite a killed recorder's file as a valid indexed one")
    q.add_argument("file")
    q.add_argument("-o", "--out", required=True, help="the new file")
    q.set_defaults(func=_log_recover)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    signal.signal(signal.SIGPIPE, signal.SIG_DFL)  # `pbrl log info f | head` ends quietly
    verbose = bool(argv) and argv[0] in ("-v", "--verbose")
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    from pbrl.logfile import LogError
    from pbrl.schema import MessageError

    rest = argv[1:] if verbose else argv
    command = rest[0] if rest else ""
    try:
        if command in ROLE_COMMANDS:
            import importlib

            module = importlib.import_module(ROLE_COMMANDS[command][0])
            return module.main(rest[1:])
        args = build_parser().parse_args(argv)
        return args.func(args)
    except (ConfigError, LogError, MessageError) as exc:
        print(f"pbrl {command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
