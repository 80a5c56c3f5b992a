"""Start a run's role processes, restart the ones that die, and stop them all in order.

Each :class:`Child` is one ``pbrl <role> ...`` command, started in its own process group (so a
Ctrl-C at the terminal reaches only the supervisor, which then stops the children in order). A
child that exits uninvited, or whose liveliness token ``status/<role>/<id>`` is gone for longer
than ``liveliness_timeout_s`` (hung, or cut off from the router), is restarted with exponential
backoff until it has used ``max_restarts``; a restarted role rejoins the run under a new
incarnation. The count is forgiven once a child has run healthy (alive, and holding its token if
it announces one) for ``restart_reset_s``, so a role that fails once a day is not stopped for good
on the fourth day. A child that exits with ``EXIT_STOP_RUN`` is never restarted: it hit a failure a
restart cannot cure, and the run stops with its reason. The children marked ``final`` (the
learner, the evaluator) end the run once every one of them has exited 0. A failure that stops the
run carries the last lines of the child's log.

A child may run on another host: ``prefix`` is the command that runs a command there (``ssh
user@host``, or ``ip netns exec NS``). The remote process writes its PID to a file, so stopping it
is ``prefix kill -INT <pid>`` rather than relying on the ssh connection.
"""

from __future__ import annotations

import logging
import os
import shlex
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from deploy.roles import DEFAULT_STOP_ORDER, ROLES
from pbrl.process import EXIT_STOP_RUN, supervised_env

log = logging.getLogger("supervisor")

STOP_TIMEOUT_S = 20.0
LOG_TAIL_LINES = 20


@dataclass
class Supervision:
    """How a run's roles are watched: keys of a ``local:`` section and of a cluster file alike."""

    max_restarts: int = 3
    restart_backoff_s: float = 1.0
    restart_reset_s: float = 300.0   # a role that ran healthy this long has its restarts forgiven
    liveliness_timeout_s: float = 30.0
    start_timeout_s: float = 60.0


@dataclass
class Child:
    name: str                       # the process id on the bus (--id)
    role: str                       # the liveliness role: actor, learner, reward-service, ...
    argv: list[str]                 # arguments after ``pbrl``
    host: str = "local"
    prefix: list[str] = field(default_factory=list)   # runs a command on ``host``; [] = here
    workdir: str = ""               # remote: directory to run in
    python: str = ""                # remote: the python that has pbrl; "" = this interpreter
    restart: bool = True
    final: bool = False             # the run ends when every final child has exited 0
    env: dict[str, str] = field(default_factory=dict)
    # state
    proc: subprocess.Popen | None = None
    restarts: int = 0
    started_at: float = 0.0
    seen_alive: bool = False
    healthy_since: float | None = None   # alive (and its token seen) without a break since then
    missing_since: float | None = None
    next_start: float | None = None
    state: str = "pending"          # pending, running, restarting, exited, failed, stopped
    exit_codes: list[int] = field(default_factory=list)

    @property
    def announces(self) -> bool:
        """Holds a liveliness token (every role but the router)."""
        return self.role != "router"

    @property
    def stop_order(self) -> int:
        role = ROLES.get(self.role)
        return role.stop_order if role else DEFAULT_STOP_ORDER

    @property
    def remote(self) -> bool:
        return bool(self.prefix)

    def pidfile(self, run: str) -> str:
        return f"/tmp/pbrl-{run}-{self.name}.pid"

    def command(self, run: str) -> list[str]:
        python = self.python or sys.executable
        if not self.remote:
            return [python, "-m", "pbrl.cli", *self.argv]
        inner = "echo $$ > {pid}; {cd}exec env {env} {py} -m pbrl.cli {args}".format(
            pid=shlex.quote(self.pidfile(run)),
            cd=f"cd {shlex.quote(self.workdir)} && " if self.workdir else "",
            env=" ".join(shlex.quote(f"{k}={v}") for k, v in {"PYTHONUNBUFFERED": "1", **self.env}.items()),
            py=shlex.quote(python), args=" ".join(shlex.quote(a) for a in self.argv))
        return on_host(self.prefix, inner)


def on_host(prefix: list[str], script: str) -> list[str]:
    """The command that runs the shell ``script`` through ``prefix``: ssh hands its arguments to
    the remote shell as one string, other prefixes (``ip netns exec NS``) exec an argv."""
    if Path(prefix[0]).name == "ssh":
        return [*prefix, "sh -c " + shlex.quote(script)]
    return [*prefix, "sh", "-c", script]


def log_tail(path: Path, lines: int = LOG_TAIL_LINES) -> str:
    """The last ``lines`` lines of a (possibly long) log file; "" if it cannot be read."""
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            f.seek(max(0, f.tell() - 64 * 1024))   # room for a traceback's long lines
            data = f.read()
    except OSError:
        return ""
    return "\n".join(data.decode(errors="replace").splitlines()[-lines:])


class Supervisor:
    """Call :meth:`start` once, then :meth:`poll` in a loop until :attr:`finished`; then :meth:`stop`."""

    def __init__(self, children: list[Child], run: str, log_dir: Path, bus=None,
                 max_restarts: int = 3, backoff_s: float = 1.0, max_backoff_s: float = 30.0,
                 liveliness_timeout_s: float = 30.0, restart_reset_s: float = 300.0):
        self.children = children
        self.run = run
        self.log_dir = Path(log_dir)
        self.bus = bus
        self.max_restarts = max_restarts
        self.backoff_s = backoff_s
        self.max_backoff_s = max_backoff_s
        self.liveliness_timeout_s = liveliness_timeout_s
        self.restart_reset_s = restart_reset_s
        self.finished = False       # every final child exited 0
        self.failed: str = ""       # why the run cannot go on
        self.events: list[str] = []
        self._last_liveliness = 0.0

    # -- lifetime of one child

    def _launch(self, child: Child) -> None:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        out = open(self.log_dir / f"{child.name}.log", "ab")
        out.write(f"--- {time.strftime('%H:%M:%S')} start {shlex.join(child.command(self.run))}\n".encode())
        out.flush()
        child.proc = subprocess.Popen(
            child.command(self.run), stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            start_new_session=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1", **supervised_env(), **child.env})
        out.close()
        child.started_at = time.monotonic()
        child.seen_alive = not child.announces
        child.healthy_since = child.started_at if child.seen_alive else None
        child.missing_since = None
        child.next_start = None
        child.state = "running"

    def start(self, child: Child | None = None) -> None:
        for c in [child] if child else self.children:
            self._launch(c)

    def _signal(self, child: Child, sig: int) -> None:
        if child.proc is None or child.proc.poll() is not None:
            return
        if child.remote:
            subprocess.run(on_host(child.prefix, f"kill -{int(sig)} $(cat {child.pidfile(self.run)})"),
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=15)
        else:
            try:
                os.killpg(child.proc.pid, sig)
            except ProcessLookupError:
                pass

    def _note(self, text: str) -> None:
        log.info("%s", text)
        self.events.append(f"{time.strftime('%H:%M:%S')} {text}")

    def _log_path(self, child: Child) -> Path:
        return self.log_dir / f"{child.name}.log"

    def _fail(self, child: Child, text: str) -> None:
        child.state = "failed"
        self._note(f"{text}; not restarted")
        tail = log_tail(self._log_path(child))
        self.failed = f"{text} (log: {self._log_path(child)})"
        if tail:
            self.failed += f"\nlast lines of {child.name}'s log:\n{tail}"

    def _died(self, child: Child, why: str) -> None:
        child.healthy_since = None
        if child.exit_codes and child.exit_codes[-1] == EXIT_STOP_RUN:
            self._fail(child, f"{child.name} {why}: it asked to stop the run, as a restart "
                              "cannot cure its failure")
        elif child.restart and child.restarts < self.max_restarts:
            delay = min(self.max_backoff_s, self.backoff_s * 2 ** child.restarts)
            child.restarts += 1
            child.state = "restarting"
            child.next_start = time.monotonic() + delay
            self._note(f"{child.name} {why}; restart {child.restarts}/{self.max_restarts} in {delay:.0f} s")
        else:
            tries = f" after {child.restarts} restarts" if child.restarts else ""
            self._fail(child, f"{child.name} {why}{tries}")

    def _forgive(self, child: Child, now: float) -> None:
        """Reset the restart count of a child that has run healthy for ``restart_reset_s``."""
        if child.restarts and child.healthy_since is not None \
                and now - child.healthy_since >= self.restart_reset_s:
            self._note(f"{child.name} ran healthy for {now - child.healthy_since:.0f} s: "
                       f"its {child.restarts} restart(s) are forgiven")
            child.restarts = 0

    # -- watching

    def _alive_ids(self) -> set[tuple[str, str]] | None:
        if self.bus is None:
            return None
        now = time.monotonic()
        if now - self._last_liveliness < 1.0:
            return None
        self._last_liveliness = now
        alive = set()
        for key in self.bus.members():
            parts = key.split("/")        # pbrl/<run>/status/<role>/<id>
            alive.add((parts[-2], parts[-1]))
        return alive

    def poll(self) -> None:
        now = time.monotonic()
        alive = self._alive_ids()
        for child in self.children:
            if child.state == "restarting" and child.next_start is not None and now >= child.next_start:
                self._launch(child)
                continue
            if child.state != "running" or child.proc is None:
                continue
            code = child.proc.poll()
            if code is not None:
                child.exit_codes.append(code)
                if child.final and code == 0:
                    child.state = "exited"
                    self._note(f"{child.name} finished")
                    self.finished = all(c.state == "exited" for c in self.children if c.final)
                elif code == 0 and not child.restart:
                    child.state = "exited"
                else:
                    self._died(child, f"exited with status {code}")
                continue
            if alive is not None and child.announces:
                self._check_token(child, alive, now)
            self._forgive(child, now)

    def _check_token(self, child: Child, alive: set[tuple[str, str]], now: float) -> None:
        if (child.role, child.name) in alive:
            child.seen_alive = True
            child.missing_since = None
            child.healthy_since = child.healthy_since or now
        elif child.seen_alive:
            child.healthy_since = None
            child.missing_since = child.missing_since or now
            if now - child.missing_since > self.liveliness_timeout_s:
                self._note(f"{child.name} lost its liveliness token for "
                           f"{now - child.missing_since:.0f} s: killing it")
                self._signal(child, signal.SIGKILL)
                child.proc.wait(timeout=10)
                child.exit_codes.append(child.proc.returncode)
                self._died(child, "stopped answering")

    def wait_alive(self, child: Child, timeout: float) -> bool:
        """Block until ``child`` holds its liveliness token (or exits); True if it does."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if child.proc is not None and child.proc.poll() is not None:
                return False
            if self.bus is not None and any(k.endswith(f"/status/{child.role}/{child.name}")
                                            for k in self.bus.members(child.role)):
                child.seen_alive = True
                child.healthy_since = child.healthy_since or time.monotonic()
                return True
            time.sleep(0.2)
        return False

    def stop(self) -> None:
        """SIGINT every child, lowest ``stop_order`` first, each group waited for (SIGKILL after
        STOP_TIMEOUT_S); the recorder stops after everything it records."""
        for order in sorted({c.stop_order for c in self.children}):
            group = [c for c in self.children if c.stop_order == order]
            for c in group:
                if c.state == "restarting":
                    c.state = "stopped"
                self._signal(c, signal.SIGINT)
            for c in group:
                if c.proc is None:
                    continue
                try:
                    c.proc.wait(timeout=STOP_TIMEOUT_S)
                except subprocess.TimeoutExpired:
                    self._note(f"{c.name} did not stop within {STOP_TIMEOUT_S:.0f} s: killed")
                    self._signal(c, signal.SIGKILL)
                    c.proc.wait(timeout=10)
                if c.state == "running":
                    c.state = "stopped"
