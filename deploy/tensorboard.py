"""``pbrl tensorboard``: TensorBoard scalars of a live run (``--run RUN``, until Ctrl-C) or of a
logged one (``FILE``), written the way a supervised run writes its own (deploy.status.RunMonitor)."""

from __future__ import annotations

import argparse

from deploy.status import RunMonitor
from pbrl.bus import topics as T
from pbrl.bus.session import Bus
from pbrl.config import ConfigError, add_bus_arguments, bus_config_from_args
from pbrl.log.reader import LogReader
from pbrl.process import StopSignal


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="pbrl tensorboard", description=__doc__)
    add_bus_arguments(p)
    p.add_argument("file", nargs="?", help="a run folder or log to convert (omit with --run)")
    p.add_argument("--run", help="follow this live run until Ctrl-C")
    p.add_argument("--id", default="tensorboard", help="this process's id on the bus")
    p.add_argument("--out", required=True, help="TensorBoard log directory")
    args = p.parse_args(argv)
    if args.file:
        monitor = RunMonitor(None, args.out)
        with LogReader(args.file) as log:
            run_id = log.run_id
            for m in log.messages([T.METRICS_ALL]):
                monitor.feed(m.msg, m.topic)
        monitor.close()
        print(f"wrote {monitor.scalars} scalars of run {run_id} to {args.out}")
        return 0
    if not args.run:
        raise ConfigError("pbrl tensorboard: give a log FILE, or --run RUN to follow a live run")
    stop = StopSignal()
    # read-only: with --certs it joins as observer/<id> (deploy/SECURITY.md)
    with Bus(bus_config_from_args(args), args.run, "observer", args.id) as bus:
        monitor = RunMonitor(bus, args.out)
        print(f"writing TensorBoard scalars of run {args.run} to {args.out} until Ctrl-C", flush=True)
        while not stop.wait(0.5):
            monitor.poll()
        monitor.poll()
        monitor.close()
    print(f"wrote {monitor.scalars} scalars to {args.out}")
    return 0
