"""Play a recorded run back onto the bus: ``pbrl replay FILE [--speed X] [--run NEW_ID]``.

Messages go out in log-time order on the same relative keys under the new run id, with the
original gaps between them divided by ``speed`` (``--speed 0``: as fast as the subscribers take
them). Each message keeps its header (source, incarnation, seq, stamp) except the run id, which
becomes the new one, so live processes — a fresh reward service, a labeler, a dashboard, another
recorder — consume the replay as if the run were live. Raw undecodable payloads stay in the log.
"""

from __future__ import annotations

import argparse
import logging
import time

from pbrl.bus.session import Bus
from pbrl.config import BusConfig, add_bus_arguments, bus_config_from_args
from pbrl.log.reader import LogReader
from pbrl.process import StopSignal
from pbrl.bus.schema import encode

log = logging.getLogger(__name__)


def replay(path: str, cfg: BusConfig, run_id: str, speed: float = 1.0,
           topics: list[str] | None = None, wait_for: list[str] | None = None,
           wait_timeout_s: float = 30.0, stop=None) -> dict[str, int]:
    """Publish the log's messages under ``run_id``; returns the count per relative key."""
    counts: dict[str, int] = {}
    with LogReader(path) as reader, Bus(cfg, run_id, "replay", "replay") as bus:
        prefix = f"pbrl/{reader.run_id}/"
        _wait_for_roles(bus, wait_for or [], wait_timeout_s)
        publishers = {}
        first_log = None
        started = time.monotonic()
        for m in reader.messages(topics or None):
            if stop is not None and stop.is_set():
                break
            if m.msg is None or not m.topic.startswith(prefix):
                continue
            relative = m.topic[len(prefix):]
            if speed > 0:
                first_log = m.log_time_ns if first_log is None else first_log
                due = started + (m.log_time_ns - first_log) / 1e9 / speed
                pause = due - time.monotonic()
                if pause > 0:
                    time.sleep(pause)
            msg = m.msg
            msg.header.run_id = run_id
            if relative not in publishers:
                publishers[relative] = bus.publisher(bus.topics.key(relative))
            publishers[relative].put_raw(encode(msg))
            counts[relative] = counts.get(relative, 0) + 1
    return counts


def _wait_for_roles(bus: Bus, roles: list[str], timeout: float) -> None:
    """Block until a process of each role holds its liveliness token (e.g. a recorder)."""
    deadline = time.monotonic() + timeout
    for role in roles:
        while not bus.members(role):
            if time.monotonic() > deadline:
                raise RuntimeError(f"no {role} joined run {bus.run_id} within {timeout:.0f} s")
            time.sleep(0.2)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="pbrl replay", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_bus_arguments(p)
    p.add_argument("file", help="a run folder or its log file (all segments are read)")
    p.add_argument("--speed", type=float, default=1.0,
                   help="time scale: 2 = twice as fast, 0 = as fast as possible (default 1)")
    p.add_argument("--run", help="the new run id (default replay-<date>-<time>)")
    p.add_argument("--topic", action="append", metavar="PATTERN",
                   help="replay only these relative keys, e.g. 'traj/*'; repeatable (default all)")
    p.add_argument("--wait-for", action="append", metavar="ROLE", default=[],
                   help="wait until a process of this role has joined the new run (e.g. recorder)")
    args = p.parse_args(argv)
    run_id = args.run or f"replay-{time.strftime('%Y%m%d-%H%M%S')}"
    stop = StopSignal()
    print(f"replaying {args.file} as run {run_id} at "
          f"{'full speed' if args.speed <= 0 else f'{args.speed:g}x'}", flush=True)
    counts = replay(args.file, bus_config_from_args(args), run_id, args.speed, args.topic,
                    args.wait_for, stop=stop)
    print(f"replayed {sum(counts.values())} messages on {len(counts)} topics as run {run_id}"
          + (" (stopped early)" if stop.is_set() else ""), flush=True)
    return 0
