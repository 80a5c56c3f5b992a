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
user@host``, or ``ip netns exec NS``). The remote shell writes its PID and the start's token to
``/tmp/pbrl-<run>-<id>.pid`` and execs the role with ``PBRL_CHILD=<run>/<id>`` in its environment,
its stderr joined to its stdout, so that:

* stopping it is ``prefix kill -INT <pid>`` of exactly that start (the signal waits a few seconds
  for the start's token in the file, so a Ctrl-C right after a start is not lost), rather than
  relying on the ssh connection; a host the signal cannot reach has its local ssh client ended;
* ssh's own stderr carries only ssh's words: they go to the role's log as ``ssh: ...`` lines, and
  an ssh that exits 255 with words said is reported as the role's lost connection, with them;
* a start first stops (SIGINT, SIGKILL after 5 s) the process an earlier start left running on
  its host (a dropped connection leaves the remote process alive, holding the role's id), found
  by the file and checked by its environment, never a process that only reuses its PID; the end
  of the run does the same for the roles whose connection was lost, and removes the pidfiles of
  the roles that ended cleanly.

A dead link is noticed by ssh itself once the host's ``ssh_options`` ask for it
(``-o ServerAliveInterval=5 -o ServerAliveCountMax=3``), else when the role's liveliness token
is gone for ``liveliness_timeout_s``.
"""

from __future__ import annotations

import logging
import os
import shlex
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

from deploy.roles import DEFAULT_STOP_ORDER, ROLES
from pbrl.process import EXIT_STOP_RUN, supervised_env

log = logging.getLogger("supervisor")

STOP_TIMEOUT_S = 20.0
LOG_TAIL_LINES = 20
REMOTE_SIGNAL_TIMEOUT_S = 15.0   # one ``prefix kill`` (an ssh round trip)
SSH_EXIT_ERROR = 255             # ssh's own failure (or the remote process died of a signal)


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
    token: str = ""                 # remote: names this start in the pidfile
    lingers: bool = False           # remote: its connection was lost, its process may still run there
    transport_lines: deque = field(default_factory=lambda: deque(maxlen=LOG_TAIL_LINES))  # ssh's stderr
    transport_reader: threading.Thread | None = None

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

    @property
    def over_ssh(self) -> bool:
        return self.remote and Path(self.prefix[0]).name == "ssh"

    def pidfile(self, run: str) -> str:
        return f"/tmp/pbrl-{run}-{self.name}.pid"

    def marker(self, run: str) -> str:
        """The environment entry the remote process carries: it tells it from a reused PID."""
        return f"PBRL_CHILD={run}/{self.name}"

    def _shell_setup(self, run: str) -> str:
        return (f"PF={shlex.quote(self.pidfile(run))}; M={shlex.quote(self.marker(run))}; "
                """ours() { tr '\\0' '\\n' 2>/dev/null < /proc/"$1"/environ | grep -qxF "$M"; }; """)

    def command(self, run: str) -> list[str]:
        python = self.python or sys.executable
        if not self.remote:
            return [python, "-m", "pbrl.cli", *self.argv]
        env = {self.marker(run).split("=", 1)[0]: self.marker(run).split("=", 1)[1],
               "PYTHONUNBUFFERED": "1", **self.env}
        inner = "exec 2>&1; {setup}{reap}echo \"$$\" {token} > \"$PF\" || exit 2; {cd}exec env {env} {py} -m pbrl.cli {args}".format(
            setup=self._shell_setup(run), reap=_REAP, token=shlex.quote(self.token or "0"),
            cd=f"cd {shlex.quote(self.workdir)} && " if self.workdir else "",
            env=" ".join(shlex.quote(f"{k}={v}") for k, v in env.items()),
            py=shlex.quote(python), args=" ".join(shlex.quote(a) for a in self.argv))
        return on_host(self.prefix, inner)

    def describe(self, run: str) -> str:
        """The start line of its log: the command, without the remote side's wrapper."""
        if not self.remote:
            return shlex.join(self.command(run))
        cd = f"cd {shlex.quote(self.workdir)} && " if self.workdir else ""
        role = shlex.join([self.python or sys.executable, "-m", "pbrl.cli", *self.argv])
        return f"{shlex.join(self.prefix)}: {cd}{role} (pid in {self.pidfile(run)})"

    def signal_script(self, run: str, sig: int) -> str:
        """Shell that sends ``sig`` to this start's remote process: exit 0 sent, 1 it is gone,
        3 this start never wrote its PID (its command never ran there)."""
        return (self._shell_setup(run) + "i=0; while :; do "
                f"if read pid tok 2>/dev/null < \"$PF\" && [ \"$tok\" = {shlex.quote(self.token or '0')} ]; "
                f"then kill -{int(sig)} \"$pid\"; exit $?; fi; "
                "[ $i -ge 50 ] && exit 3; i=$((i+1)); sleep 0.1; done")

    def reap_script(self, run: str) -> str:
        """Shell that stops whatever process of this child an earlier start left on its host."""
        return self._shell_setup(run) + _REAP + "exit 0"


# what ssh says when it never ran the command (else the connection was lost, the command may run on)
_SSH_NEVER_CONNECTED = ("Permission denied", "connect to host", "Could not resolve hostname",
                        "Host key verification failed", "kex_exchange_identification",
                        "Connection closed by", "banner exchange", "Too many authentication failures")

# the process the pidfile names, if it is still this child's (its environment says so): SIGINT,
# 5 s to leave the run, then SIGKILL; it says so in the log
_REAP = ('if read old tok 2>/dev/null < "$PF" && ours "$old"; then kill -INT "$old"; i=0; '
         'while ours "$old" && [ $i -lt 50 ]; do sleep 0.1; i=$((i+1)); done; '
         'ours "$old" && kill -KILL "$old"; '
         'echo "pbrl launch: stopped the earlier process $old of this role, left running on $(uname -n)"; fi; ')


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
        self._launches = 0

    # -- lifetime of one child

    def _launch(self, child: Child) -> None:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self._launches += 1
        child.token = f"{os.getpid()}-{self._launches}"
        command = child.command(self.run)
        out = open(self._log_path(child), "ab")
        out.write(f"--- {time.strftime('%H:%M:%S')} start {child.describe(self.run)}\n".encode())
        out.flush()
        child.transport_lines.clear()
        child.proc = subprocess.Popen(
            command, stdout=out, stderr=subprocess.PIPE if child.over_ssh else subprocess.STDOUT,
            stdin=subprocess.DEVNULL, start_new_session=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1", **supervised_env(), **child.env})
        out.close()
        if child.over_ssh:
            # the remote side joins the role's stderr to its stdout: what comes here is ssh's own
            child.transport_reader = threading.Thread(
                target=_copy_transport_lines, args=(child.proc.stderr, self._log_path(child), child.transport_lines),
                name=f"ssh-stderr-{child.name}", daemon=True)
            child.transport_reader.start()
        child.started_at = time.monotonic()
        child.seen_alive = not child.announces
        child.healthy_since = child.started_at if child.seen_alive else None
        child.missing_since = None
        child.next_start = None
        child.lingers = False
        child.state = "running"

    def start(self, child: Child | None = None) -> None:
        for c in [child] if child else self.children:
            self._launch(c)

    def _signal(self, child: Child, sig: int) -> None:
        if child.proc is None or child.proc.poll() is not None:
            return
        if not child.remote:
            self._kill_local(child, sig)
            return
        why = self._on_host(child, child.signal_script(self.run, sig))
        if why is None or why == 1:   # sent, or the process there is already gone
            return
        # The host cannot be reached (the process there, if any, is stopped by the next start),
        # or this start never ran there: end the local end of the connection instead.
        what = ("its command never started there" if why == 3 else
                f"the kill there exited with status {why}" if isinstance(why, int) else
                f"cannot reach its host {child.host}: {why}")
        self._note(f"{child.name}: {signal.Signals(sig).name} not delivered ({what}): ending its "
                   f"{Path(child.prefix[0]).name} here")
        child.lingers = child.lingers or why != 3
        self._kill_local(child, signal.SIGKILL if sig == signal.SIGKILL else signal.SIGTERM)

    def _signal_all(self, children: list[Child], sig: int) -> None:
        """``_signal`` each child, the remote ones side by side (each is a round trip)."""
        remote = [c for c in children if c.remote and c.proc is not None and c.proc.poll() is None]
        for c in children:
            if c not in remote:
                self._signal(c, sig)
        threads = [threading.Thread(target=self._signal, args=(c, sig), name=f"signal-{c.name}")
                   for c in remote]
        for t in threads:
            t.start()
        for t in threads:
            t.join()

    def _on_host(self, child: Child, script: str):
        """Run ``script`` on the child's host: None when it exits 0, else its exit status (an
        int) or what went wrong (a str: the transport's failure)."""
        try:
            done = subprocess.run(on_host(child.prefix, script), stdin=subprocess.DEVNULL,
                                  capture_output=True, timeout=REMOTE_SIGNAL_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            return f"no answer within {REMOTE_SIGNAL_TIMEOUT_S:.0f} s"
        except OSError as exc:
            return str(exc)
        if done.returncode == 0:
            return None
        if child.over_ssh and done.returncode == SSH_EXIT_ERROR:
            words = (done.stderr or done.stdout).decode(errors="replace").strip().splitlines()
            return f"ssh: {words[-1]}" if words else "ssh failed (exit 255)"
        return done.returncode

    @staticmethod
    def _kill_local(child: Child, sig: int) -> None:
        try:
            os.killpg(child.proc.pid, sig)
        except ProcessLookupError:
            pass

    def _kill_and_wait(self, child: Child) -> None:
        """SIGKILL the child (there, and the local end if that does not end it) and reap it."""
        self._signal(child, signal.SIGKILL)
        try:
            child.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self._kill_local(child, signal.SIGKILL)
            child.proc.wait(timeout=10)
        self._join_transport(child)

    @staticmethod
    def _join_transport(child: Child) -> None:
        if child.transport_reader is not None:
            child.transport_reader.join(timeout=2)
            child.transport_reader = None

    def _reap_remote(self, child: Child) -> None:
        """Stop the process a lost connection left running on the child's host."""
        why = self._on_host(child, child.reap_script(self.run))
        if why is not None:
            self._note(f"{child.name}: cannot make sure its process on {child.host} has stopped: {why}")
        child.lingers = why is not None   # its pidfile stays, for the next start of this run to look at

    def _remove_pidfiles(self) -> None:
        """One ``rm`` per host of the pidfiles of the remote children that ended there cleanly
        (their connection worked to the end), the hosts side by side."""
        hosts: dict[tuple[str, ...], list[Child]] = {}
        for c in self.children:
            if c.remote and c.proc is not None and c.proc.returncode not in (None, SSH_EXIT_ERROR) \
                    and c.proc.returncode >= 0 and not c.lingers:
                hosts.setdefault(tuple(c.prefix), []).append(c)
        threads = [threading.Thread(target=self._on_host, name=f"rm-pidfiles-{kids[0].host}", args=(
            kids[0], "rm -f " + " ".join(shlex.quote(k.pidfile(self.run)) for k in kids)))
            for kids in hosts.values()]
        for t in threads:
            t.start()
        for t in threads:
            t.join()

    def _exit_reason(self, child: Child, code: int) -> str:
        """What a child's exit says, a lost ssh connection told apart from the role's own exit."""
        if not child.over_ssh:
            return f"exited with status {code}"
        self._join_transport(child)
        dest = child.prefix[-1]
        said = [line for line in child.transport_lines if line.strip()]
        if code == SSH_EXIT_ERROR and said:
            if any(words in said[-1] for words in _SSH_NEVER_CONNECTED):
                return f"could not reach {child.host} over ssh ({said[-1]})"
            child.lingers = True
            return f"lost its ssh connection to {dest} ({said[-1]})"
        if code < 0:
            child.lingers = True
            return f"lost its ssh connection to {dest} (its ssh was killed by {_signal_name(-code)})"
        if code == SSH_EXIT_ERROR:   # ssh said nothing: the process there died of a signal
            child.lingers = True
            return f"exited with status {code} (killed by a signal on {child.host}, or ssh failed)"
        return f"exited with status {code}"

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
                    self._died(child, self._exit_reason(child, code))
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
                self._kill_and_wait(child)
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
            self._signal_all(group, signal.SIGINT)
            for c in group:
                if c.proc is None:
                    continue
                try:
                    c.proc.wait(timeout=STOP_TIMEOUT_S)
                except subprocess.TimeoutExpired:
                    self._note(f"{c.name} did not stop within {STOP_TIMEOUT_S:.0f} s: killed")
                    self._kill_and_wait(c)
                self._join_transport(c)
                if c.remote and c.lingers:
                    self._reap_remote(c)   # a lost connection may have left it running there
                if c.state == "running":
                    c.state = "stopped"
        self._remove_pidfiles()


def _signal_name(sig: int) -> str:
    try:
        return signal.Signals(sig).name
    except ValueError:
        return f"signal {sig}"


def _copy_transport_lines(pipe, log_path: Path, lines: deque) -> None:
    """ssh's stderr into the role's log, as ``ssh: ...`` lines, the last ones kept in ``lines``."""
    with pipe, open(log_path, "ab") as out:
        for raw in pipe:
            text = raw.decode(errors="replace").rstrip()
            lines.append(text)
            out.write(f"ssh: {text}\n".encode())
            out.flush()
