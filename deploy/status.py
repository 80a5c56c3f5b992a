"""What a supervised run shows while it runs: the roles' metrics as a live status (and as
TensorBoard scalars), and the loop that drives the :class:`~deploy.supervisor.Supervisor`.

Every role publishes ``Metrics`` on ``metrics/<id>``; the monitor keeps the newest of each source
and writes each numeric value as the scalar ``<role>/<name>`` at the message's step (env steps for
the learner and actors, labels for the reward service).
"""

from __future__ import annotations

import math
import signal
import sys
import threading
import time
from pathlib import Path

from rich.console import Console, Group
from rich.live import Live
from rich.table import Table

from deploy.roles import ROLES
from deploy.supervisor import Supervisor
from pbrl.bus import schema as S
from pbrl.bus import validate as V
from pbrl.bus.session import Bus

# scalars kept out of TensorBoard: counters that only say the process is alive
_TB_SKIP = {"granted_chunks", "chunks", "policy_version", "pending_chunks"}


class RunMonitor:
    """The newest metrics of every source (``bus`` given: from metrics/*, see :meth:`poll`; else
    fed with :meth:`take`), written as TensorBoard scalars when ``tensorboard_dir`` is given."""

    def __init__(self, bus: Bus | None, tensorboard_dir: Path | None = None):
        self._metrics = bus.subscribe(bus.topics.metrics("*"), S.Metrics, capacity=4096) if bus else None
        self.refusals = bus.refusals if bus else V.Refusals()
        self.latest: dict[str, tuple[str, int, dict[str, float]]] = {}   # source -> (role, step, values)
        self.scalars = 0
        self.writer = None
        if tensorboard_dir is not None:
            from tensorboardX import SummaryWriter

            self.writer = SummaryWriter(str(tensorboard_dir), flush_secs=5)

    def poll(self) -> None:
        if self._metrics is not None:
            for got in self._metrics.drain(4096):
                self.feed(got.msg, got.key)

    def feed(self, m: S.Metrics, key: str) -> None:
        """Take one Metrics from the bus or a log: checked, and whatever goes wrong is counted,
        never raised (the supervising process outlives any message)."""
        with self.refusals.guard(key):
            V.check_metrics(m, key)
            self.take(m)

    def take(self, m: S.Metrics) -> None:
        values = dict(m.values)
        # merged: a role's report between two evaluations keeps its last evaluation's figures
        earlier = self.latest.get(m.header.source_id, (None, 0, {}))[2]
        self.latest[m.header.source_id] = (m.role, int(m.step), {**earlier, **values})
        if self.writer is None or m.role not in ("learner", "evaluator", "reward-service"):
            return
        wall = m.header.stamp_ns / 1e9
        for name, value in values.items():
            if name not in _TB_SKIP and math.isfinite(value):
                self.writer.add_scalar(f"{m.role}/{name}", value, int(m.step), walltime=wall)
                self.scalars += 1

    def values(self, role: str) -> dict[str, float]:
        """The newest metrics of the first source of ``role`` (the learner, the reward service)."""
        for r, _, values in self.latest.values():
            if r == role:
                return values
        return {}

    def summary(self) -> dict[str, float]:
        learner, service = self.values("learner"), self.values("reward-service")
        evaluations = self.values("evaluator") or learner  # the learner's own: evaluate_in_loop
        out = {k: learner[k] for k in ("env_steps", "updates", "updates_per_s", "train_return") if k in learner}
        out.update({k: evaluations[k] for k in ("eval_return", "eval_predicted_return", "eval_random_return",
                                                "eval_success") if k in evaluations})
        out.update({k: service[k] for k in ("labels", "budget_total", "heldout_accuracy",
                                            "env_reward_agreement", "model_version") if k in service})
        return out

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def _fmt(value: float | None, spec: str = ",.0f") -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    return format(value, spec)


def progress_line(monitor: RunMonitor, total_steps: int = 0) -> str:
    s = monitor.summary()
    steps = _fmt(s.get("env_steps")) + (f"/{total_steps:,}" if total_steps else "")
    budget = int(s.get("budget_total", 0) or 0)
    labels = _fmt(s.get("labels")) + (f"/{budget:,}" if budget else "")
    return (f"env steps {steps}  updates {_fmt(s.get('updates'))} ({_fmt(s.get('updates_per_s'), '.1f')}/s)  "
            f"labels {labels}  r̂ accuracy {_fmt(s.get('heldout_accuracy'), '.2f')} "
            f"(agreement {_fmt(s.get('env_reward_agreement'), '.2f')}, v{_fmt(s.get('model_version'))})  "
            f"eval return {_fmt(s.get('eval_return'), ',.1f')}")


def status_view(sup: Supervisor, monitor: RunMonitor, total_steps: int = 0):
    table = Table(title=f"run {sup.run}", expand=False)
    for col in ("process", "role", "host", "state", "restarts", "env steps", "note"):
        table.add_column(col)
    for c in sup.children:
        role, step, values = monitor.latest.get(c.name, (c.role, None, {}))
        note = ""
        if c.role == "actor" and values:
            note = f"{_fmt(values.get('env_steps_per_s'), '.0f')} steps/s"
        elif c.role == "recorder" and values:
            note = f"{_fmt(values.get('written'))} messages, gaps {_fmt(values.get('gaps'))}"
        elif c.role == "labeler":
            note = "human page" if "--teacher" in c.argv and "human" in c.argv else ""
        state = c.state if c.seen_alive or c.state != "running" else "starting"
        table.add_row(c.name, c.role, c.host, state, str(c.restarts),
                      _fmt(values.get("env_steps")) if values else "", note)
    lines = [table, progress_line(monitor, total_steps)]
    lines += sup.events[-4:]
    return Group(*lines)


def supervise(sup: Supervisor, monitor: RunMonitor, total_steps: int = 0,
              plain_every_s: float = 15.0, console: Console | None = None) -> str:
    """Drive the run until the final role finishes, a role fails for good, or SIGINT/SIGTERM;
    returns why it ended: "finished", "interrupted" or the failure."""
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    console = console or Console(file=sys.stdout)
    live = Live(status_view(sup, monitor, total_steps), console=console, refresh_per_second=2,
                transient=False) if console.is_terminal else None
    next_plain = time.monotonic() + plain_every_s
    reported = 0
    try:
        if live is not None:
            live.start()
        while not stop.is_set() and not sup.finished and not sup.failed:
            sup.poll()
            monitor.poll()
            if live is not None:
                live.update(status_view(sup, monitor, total_steps))
            else:
                for event in sup.events[reported:]:
                    print(event, flush=True)
                reported = len(sup.events)
                if time.monotonic() >= next_plain:
                    print(progress_line(monitor, total_steps), flush=True)
                    next_plain = time.monotonic() + plain_every_s
            stop.wait(0.25)
    finally:
        if live is not None:
            live.stop()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    monitor.poll()
    if sup.finished:
        return "finished"
    return sup.failed or "interrupted"


def run_supervised(sup: Supervisor, open_bus, tensorboard_dir: Path, start_timeout_s: float,
                   total_steps: int = 0) -> tuple[str, dict[str, float]]:
    """The whole life of a supervised run: start the routers, open the supervisor's own bus
    (``open_bus()``), start every other child in order (waiting for each role that ``waits_alive``
    to hold its liveliness token), supervise, then stop everything in order. Returns why it ended and the
    last summary metrics."""
    bus = monitor = None
    outcome = "failed to start"
    try:
        for child in sup.children:
            if child.role == "router":
                sup.start(child)
        bus = open_bus()
        sup.bus = bus
        monitor = RunMonitor(bus, tensorboard_dir)
        for child in sup.children:
            if child.role == "router":
                continue
            sup.start(child)
            waits = child.role in ROLES and ROLES[child.role].waits_alive
            if waits and not sup.wait_alive(child, start_timeout_s):
                raise RuntimeError(f"{child.name} on {child.host} did not start: "
                                   f"see {sup.log_dir / (child.name + '.log')}")
        outcome = supervise(sup, monitor, total_steps)
    except KeyboardInterrupt:
        outcome = "interrupted"
    except RuntimeError as exc:
        outcome = str(exc)
    finally:
        summary = monitor.summary() if monitor is not None else {}
        sup.bus = None
        if monitor is not None:
            monitor.close()
        if bus is not None:
            bus.close()
        sup.stop()
    return outcome, summary
