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
    links = None
    if args.resumed_from:
        from pbrl.logfile import LogReader

        with LogReader(args.resumed_from) as old:
            links = {"file": args.resumed_from, "run_id": old.run_id}
    return run_recorder(cfg, args.run, args.out, process_id=args.id, run_config=run_config,
                        flush_interval_s=args.flush_interval, resumed_from=links,
                        reserve_bytes=int(args.disk_reserve_mb * (1 << 20)))


def _log_info(args: argparse.Namespace) -> int:
    from pbrl.logfile import LogReader, format_info

    with LogReader(args.file) as log:
        print(format_info(log.summary()))
    return 0


def _log_recover(args: argparse.Namespace) -> int:
    from pbrl.logfile import recover, recover_segments

    if args.out:
        done = [(args.out, recover(args.file, args.out))]
    else:
        done = recover_segments(args.file)
        if not done:
            print(f"{args.file}: every segment is finished; nothing to recover")
    for out, report in done:
        print(
            f"recovered {report.messages} messages in {report.chunks} chunks "
            f"and {report.metadata} metadata records into {out}; reading stopped at: "
            f"{report.stopped_by}" + ("" if args.out else f" (original bytes: {out}.unfinished)")
        )
    return 0


def _replay(args: argparse.Namespace) -> int:
    import time as _time

    from pbrl.replay import replay

    cfg = bus_config_from_args(args)
    run_id = args.run or f"replay-{_time.strftime('%Y%m%d-%H%M%S')}"
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    print(f"replaying {args.file} as run {run_id} at "
          f"{'full speed' if args.speed <= 0 else f'{args.speed:g}x'}", flush=True)
    counts = replay(args.file, cfg, run_id, args.speed, args.topic, args.wait_for, stop=stop)
    print(f"replayed {sum(counts.values())} messages on {len(counts)} topics as run {run_id}"
          + (" (stopped early)" if stop.is_set() else ""), flush=True)
    return 0


def _offline_reward(args: argparse.Namespace) -> int:
    from labeler.teachers import LabelerConfig
    from pbrl.config import from_dict, parse_overrides
    from pbrl.schema import encode
    from reward_service.offline import refit, service_config

    cfg = service_config(args.file, parse_overrides(args.set))
    teacher = None
    if args.teacher:
        values = {"teacher": args.teacher, "seed": args.seed}
        if args.eps is not None:
            values["epsilon"] = args.eps
        teacher = from_dict(LabelerConfig, values, "labeler")
    result = refit(args.file, cfg, teacher)
    print("\n".join(result.lines()))
    if args.out:
        with open(args.out, "wb") as f:
            f.write(encode(result.model.to_snapshot()))
        print(f"refit model written to {args.out}")
    return 0


def _offline_policy(args: argparse.Namespace) -> int:
    from learner.offline import OfflinePolicyConfig, train
    from pbrl.config import from_dict, parse_overrides
    from pbrl.policy_nets import to_message
    from pbrl.schema import encode

    values = parse_overrides(args.set)
    values.update({k: v for k, v in (("algo", args.algo), ("updates", args.updates)) if v is not None})
    cfg = from_dict(OfflinePolicyConfig, values, "offline policy")
    model = None
    if args.reward == "model":
        from reward_service.offline import refit, service_config

        fitted = refit(args.file, service_config(args.file, {}))
        print("\n".join(fitted.lines()))
        model = fitted.model
    result = train(args.file, cfg, model)
    print(f"{cfg.algo} on {result['transitions']:,} logged transitions of {result['env']} "
          f"({'refit reward model' if model else 'env reward'}), {cfg.updates:,} updates in "
          f"{result['train_seconds']} s: eval return {result['eval_return']:.1f} "
          f"(random policy {result['random_return']:.1f})")
    if args.out:
        with open(args.out, "wb") as f:
            f.write(encode(to_message(result["policy"], result["spec"], 1)))
        print(f"policy written to {args.out}")
    return 0


def _tensorboard(args: argparse.Namespace) -> int:
    from deploy.status import RunMonitor

    if args.file:
        from pbrl.logfile import LogReader

        monitor = RunMonitor(None, args.out)
        with LogReader(args.file) as log:
            run_id = log.run_id
            for m in log.messages(["metrics/*"]):
                monitor.feed(m.msg, m.topic)
        monitor.close()
        print(f"wrote {monitor.scalars} scalars of run {run_id} to {args.out}")
        return 0
    if not args.run:
        raise ConfigError("pbrl tensorboard: give a log FILE, or --run RUN to follow a live run")
    from pbrl.bus import Bus

    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    with Bus(bus_config_from_args(args), args.run, "supervisor", args.id) as bus:
        monitor = RunMonitor(bus, args.out)
        print(f"writing TensorBoard scalars of run {args.run} to {args.out} until Ctrl-C", flush=True)
        while not stop.wait(0.5):
            monitor.poll()
        monitor.poll()
        monitor.close()
    print(f"wrote {monitor.scalars} scalars to {args.out}")
    return 0


def _report(args: argparse.Namespace) -> int:
    from pathlib import Path

    from pbrl.report import report

    path = Path(args.file)
    default = path / "report" if path.is_dir() else path.with_name(path.stem + "-report")
    out = args.out or str(default)
    files, text = report(args.file, out)
    print(text)
    print("plots: " + ", ".join(str(f) for f in files))
    return 0


def _state_repair(args: argparse.Namespace) -> int:
    from reward_service.store import StateError, repair_journal

    try:
        report = repair_journal(args.dir)
    except StateError as exc:
        print(f"pbrl state repair: error: {exc}", file=sys.stderr)
        return 2
    print("\n".join(report.lines()))
    return 0


# command -> (module with main(argv) -> int, one-line help)
ROLE_COMMANDS = {
    "actor": ("actors.main", "step environments and publish trajectory chunks"),
    "learner": ("learner.main", "train SAC or PPO on the actors' chunks, publish weights"),
    "reward-service": ("reward_service.main", "ensemble reward model: predictions and queries"),
    "labeler": ("labeler.main", "answer preference queries: scripted teachers or a person"),
    "local": ("deploy.local", "a whole preference-learning run on this host, one process per role"),
    "launch": ("deploy.launch", "start the roles of a cluster file on their hosts and supervise them"),
    "resume": ("deploy.resume", "continue a stopped or crashed pbrl local run from its log"),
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
    p.add_argument("--out", required=True,
                   help="the run's log, e.g. runs/RUN/log.mcap; a restarted recorder continues it "
                        "in a new segment (log.1.mcap, ...), never truncating one")
    p.add_argument("--id", default="recorder", help="this process's id (default recorder)")
    p.add_argument("--run-config", help="YAML file of the run's config, stored as MCAP metadata")
    p.add_argument("--resumed-from", help="the log of the run this one continues (linked in metadata)")
    p.add_argument("--flush-interval", type=float, default=0.5,
                   help="close an open chunk after this many seconds (default 0.5)")
    p.add_argument("--disk-reserve-mb", type=float, default=8,
                   help="disk space held back to finish the log when the disk fills (default 8)")
    p.set_defaults(func=_record)

    p = sub.add_parser("replay", help="play a recorded run back onto the bus under a new run id")
    add_bus_arguments(p)
    p.add_argument("file", help="a run folder or its log file (all segments are read)")
    p.add_argument("--speed", type=float, default=1.0,
                   help="time scale: 2 = twice as fast, 0 = as fast as possible (default 1)")
    p.add_argument("--run", help="the new run id (default replay-<date>-<time>)")
    p.add_argument("--topic", action="append", metavar="PATTERN",
                   help="replay only these relative keys, e.g. 'traj/*'; repeatable (default all)")
    p.add_argument("--wait-for", action="append", metavar="ROLE", default=[],
                   help="wait until a process of this role has joined the new run (e.g. recorder)")
    p.set_defaults(func=_replay)

    p = sub.add_parser("offline", help="refit the reward model or train a policy from a run's log")
    off = p.add_subparsers(dest="offline_command", required=True, metavar="WHAT")
    q = off.add_parser("reward", help="refit the reward ensemble from the logged labels")
    q.add_argument("file", help="a run folder or its log file (all segments are read)")
    q.add_argument("--teacher", help="relabel every logged query with this scripted teacher first")
    q.add_argument("--eps", type=float, help="the mistake teacher's error rate (labeler epsilon)")
    q.add_argument("--seed", type=int, default=0, help="the teacher's seed")
    q.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a reward_service key of the run's config, e.g. epochs=100")
    q.add_argument("--out", help="write the refit model (RewardModelSnapshot) to this file")
    q.set_defaults(func=_offline_reward)
    q = off.add_parser("policy", help="train a policy offline (IQL or CQL) on the logged transitions")
    q.add_argument("file", help="a run folder or its log file (all segments are read)")
    q.add_argument("--algo", choices=("iql", "cql"))
    q.add_argument("--updates", type=int, help="gradient updates (default 20000)")
    q.add_argument("--reward", choices=("model", "env"), default="model",
                   help="model: relabel with the reward model refit from the log (default); env: the env reward")
    q.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a key: hidden, batch_size, lr, expectile, temperature, cql_alpha, ...")
    q.add_argument("--out", help="write the policy (PolicyWeights) to this file")
    q.set_defaults(func=_offline_policy)

    p = sub.add_parser("tensorboard", help="TensorBoard scalars of a live run (--run) or of a log (FILE)")
    add_bus_arguments(p)
    p.add_argument("file", nargs="?", help="a run folder or log to convert (omit with --run)")
    p.add_argument("--run", help="follow this live run until Ctrl-C")
    p.add_argument("--id", default="tensorboard", help="this process's id on the bus")
    p.add_argument("--out", required=True, help="TensorBoard log directory")
    p.set_defaults(func=_tensorboard)

    p = sub.add_parser("report", help="PNG plots and a text summary of a run from its log")
    p.add_argument("file", help="a run folder or its log file (all segments are read)")
    p.add_argument("--out", help="directory for the plots (default RUN_DIR/report, or FILE without "
                                 ".mcap + -report)")
    p.set_defaults(func=_report)

    p = sub.add_parser("log", help="inspect or repair MCAP logs")
    log_sub = p.add_subparsers(dest="log_command", required=True, metavar="ACTION")
    q = log_sub.add_parser("info", help="topics, message counts, time span, config")
    q.add_argument("file", help="a run folder or a log file (all its segments are read)")
    q.set_defaults(func=_log_info)
    q = log_sub.add_parser("recover", help="rewrite a killed recorder's file as a valid indexed one")
    q.add_argument("file", help="a run folder or a log: its unfinished segments are rewritten in "
                                "place, the original bytes kept as <segment>.unfinished")
    q.add_argument("-o", "--out", help="write the recovered copy of one FILE here instead")
    q.set_defaults(func=_log_recover)

    p = sub.add_parser("state", help="inspect or repair a reward service's state directory")
    state_sub = p.add_subparsers(dest="state_command", required=True, metavar="ACTION")
    q = state_sub.add_parser("repair", help="rewrite a damaged journal with every intact record, "
                                            "keeping the original beside it")
    q.add_argument("dir", help="the state directory (--state-dir of the reward service)")
    q.set_defaults(func=_state_repair)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    verbose = bool(argv) and argv[0] in ("-v", "--verbose")
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    from pbrl.logfile import LogError
    from pbrl.schema import MessageError

    rest = argv[1:] if verbose else argv
    command = rest[0] if rest else ""
    if command == "log":
        # `pbrl log info f | head` ends quietly. Only here: a process with a zenoh session must
        # keep Python's SIG_IGN, or a peer that resets a TCP connection kills it without a word.
        signal.signal(signal.SIGPIPE, signal.SIG_DFL)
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
