"""``pbrl router``: a zenoh router every other process of a run can connect to."""

from __future__ import annotations

import argparse

from pbrl.bus import open_session
from pbrl.config import DEFAULT_ROUTER, add_bus_arguments, bus_config_from_args
from pbrl.process import StopSignal


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="pbrl router", description=__doc__)
    add_bus_arguments(p)
    args = p.parse_args(argv)
    cfg = bus_config_from_args(args, mode="router", defaults={"listen": [DEFAULT_ROUTER], "connect": []})
    session = open_session(cfg)
    stop = StopSignal()
    print(f"pbrl router listening on {', '.join(cfg.listen) or '(nothing)'}", flush=True)
    while not stop.wait(0.2):
        pass
    session.close()
    return 0
