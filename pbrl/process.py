"""What every role process shares: its command line, its typed config and its stop signal.

    parser = role_parser("actor", __doc__)
    parser.add_argument("--env", ...)
    args = parser.parse_args(argv)
    cfg = role_config(args, "actor", ActorConfig, env=args.env)   # file, then --set, then flags
    stop = StopSignal()                                             # SIGINT / SIGTERM
    with Bus(bus_config_from_args(args), args.run, "actor", args.id) as bus:
        while not stop.is_set(): ...

A role's section of the ``--config`` YAML file is the mapping under its name (``actor:``,
``learner:`` ...); ``--set KEY=VALUE`` overrides one key of it (``--set sac.lr=1e-3``).
"""

from __future__ import annotations

import argparse
import signal
import threading
from typing import Any, TypeVar

from pbrl.config import add_bus_arguments, from_dict, load_yaml, merge, parse_overrides

C = TypeVar("C")

SUPERVISOR_PID_ENV = "PBRL_SUPERVISOR_PID"


def supervised_env() -> dict[str, str]:
    """The environment entry a supervisor gives the processes it starts: they end with it."""
    import os

    return {SUPERVISOR_PID_ENV: str(os.getpid())}


def exit_with_supervisor() -> None:
    """A process started by a pbrl supervisor (``pbrl local``, ``pbrl launch``, ``pbrl sweep``)
    gets SIGTERM, its orderly stop, when the supervisor dies, even by SIGKILL: children run in
    sessions of their own (so a Ctrl-C reaches only the supervisor) and would otherwise outlive
    it. Linux only (prctl PR_SET_PDEATHSIG); elsewhere a no-op."""
    import ctypes
    import os
    import sys

    parent = os.environ.pop(SUPERVISOR_PID_ENV, None)
    if parent is None or not sys.platform.startswith("linux"):
        return
    pr_set_pdeathsig = 1
    ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, int(signal.SIGTERM))
    if os.getppid() != int(parent):   # the supervisor died before the prctl took effect
        os.kill(os.getpid(), signal.SIGTERM)


# A role that exits with this status hit a failure that a restart cannot cure (the disk is full,
# its state needs a repair): the supervisor does not restart it and stops the run with its reason.
EXIT_STOP_RUN = 3


def role_parser(role: str, description: str | None, default_id: str | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=f"pbrl {role}", description=description,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", required=True, help="run id")
    parser.add_argument("--id", default=default_id or role, help=f"process id (default {default_id or role})")
    parser.add_argument("--set", action="append", metavar="KEY=VALUE", default=[],
                        help=f"override a key of the {role} config section, repeatable")
    add_bus_arguments(parser)
    return parser


def role_section(args: argparse.Namespace, section: str) -> dict[str, Any]:
    """The role's mapping from the config file, with --set overrides applied."""
    file_values = load_yaml(args.config) if getattr(args, "config", None) else {}
    values = file_values.get(section) or {}
    return merge(values, parse_overrides(getattr(args, "set", None)))


def role_config(args: argparse.Namespace, section: str, cls: type[C], **flags: Any) -> C:
    """A typed config (nested sections allowed): file section, then --set, then flags that were
    given (not None)."""
    values = role_section(args, section)
    values.update({k: v for k, v in flags.items() if v is not None})
    return from_dict(cls, values, section)


class StopSignal:
    """Set by SIGINT or SIGTERM (installed from the main thread); poll ``is_set`` in loops."""

    def __init__(self):
        self._event = threading.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: self._event.set())

    def is_set(self) -> bool:
        return self._event.is_set()

    def set(self) -> None:
        self._event.set()

    def wait(self, timeout: float) -> bool:
        return self._event.wait(timeout)
