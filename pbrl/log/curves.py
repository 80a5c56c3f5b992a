"""A run's learning curve from its log: the evaluations (true return, success rate, env steps),
the labels the reward service held at each, and whether the learner finished.

    curve = read_run("runs/RUN")      # all segments of the run folder's log
    curve.finished, curve.final_return, curve.auc(), curve.labels_to_reach(475)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pbrl.bus import topics as T
from pbrl.bus.schema import LabelAck
from pbrl.config import load_yaml
from pbrl.log.reader import RUN_LOG, LogError, LogReader


@dataclass
class RunCurve:
    """A run's evaluations from its log, one per distinct env-step count, in order."""

    total_env_steps: int                 # the learner's target (learner.total_env_steps)
    steps: list[int] = field(default_factory=list)
    returns: list[float] = field(default_factory=list)      # eval_return: the true reward
    labels: list[int] = field(default_factory=list)         # labels the service held then
    success: list[float | None] = field(default_factory=list)

    @property
    def finished(self) -> bool:
        """The learner took its steps: its last evaluation is at the run's total (the evaluator
        evaluates the learner's final policy; a learner stopped early publishes none)."""
        return bool(self.steps) and self.steps[-1] >= self.total_env_steps > 0

    @property
    def final_return(self) -> float:
        return self.returns[-1]

    @property
    def final_success(self) -> float | None:
        return self.success[-1] if self.success else None

    def auc(self) -> float:
        """The mean eval return over the run: the trapezoid against env steps over the steps'
        range (one evaluation: its return)."""
        span = self.steps[-1] - self.steps[0] if self.steps else 0
        if span <= 0:
            return self.returns[-1]
        return float(np.trapezoid(self.returns, self.steps) / span)

    def labels_to_reach(self, threshold: float) -> float:
        """Labels held at the first evaluation whose return is >= ``threshold``; inf if none is."""
        for value, labels in zip(self.returns, self.labels):
            if value >= threshold:
                return float(labels)
        return math.inf


def _total_env_steps(config: dict | None, run_dir: Path) -> int:
    # a log recorded without --run-config: the run folder's config.yaml, as pbrl local writes it
    if not config and (run_dir / "config.yaml").exists():
        config = load_yaml(run_dir / "config.yaml")
    try:
        return int(config["learner"]["total_env_steps"])
    except (KeyError, TypeError, ValueError):
        raise LogError(f"{run_dir}: neither the log's config nor config.yaml gives "
                       "learner.total_env_steps: cannot tell whether the learner finished") from None


def read_run(run_dir: str | Path) -> RunCurve:
    """The evaluations in a run's log (all segments; the evaluator's, or the learner's own), each
    with the labels the reward service held when it was logged. Raises LogError for a log that
    cannot be read (missing, or a segment whose recorder was killed)."""
    run_dir = Path(run_dir)
    labels = 0
    evals: dict[int, tuple[float, int, float | None]] = {}
    with LogReader(run_dir) as log:
        total = _total_env_steps(log.summary().config, run_dir)
        for m in log.messages([T.METRICS_ALL, T.ACKS_ALL]):
            if m.msg is None:
                continue
            if isinstance(m.msg, LabelAck):
                labels = max(labels, int(m.msg.labels_total))
                continue
            values = m.msg.values
            if m.msg.role == "reward-service" and "labels" in values:
                labels = max(labels, int(values["labels"]))
            elif m.msg.role in ("evaluator", "learner") and "eval_env_steps" in values and "eval_return" in values:
                steps = int(values["eval_env_steps"])
                if steps not in evals:  # every later metrics message repeats the last evaluation
                    success = float(values["eval_success"]) if "eval_success" in values else None
                    evals[steps] = (float(values["eval_return"]), labels, success)
    curve = RunCurve(total)
    for steps in sorted(evals):
        value, held, success = evals[steps]
        curve.steps.append(steps)
        curve.returns.append(value)
        curve.labels.append(held)
        curve.success.append(success)
    return curve


def run_finished(run_dir: str | Path) -> bool:
    """Whether the run folder's log is readable and says the learner finished."""
    run_dir = Path(run_dir)
    if not (run_dir / RUN_LOG).exists():
        return False
    try:
        return read_run(run_dir).finished
    except LogError:
        return False
