"""Pending queries, labeler leases, answers and the label budget.

A query is handed to one labeler at a time under a lease; a lease that runs out puts the query
back in the queue, and one labeler holds at most ``max_leases_per_labeler`` at once. A label is
accepted once per query id, only from the labeler holding a live lease and only as published by
that labeler's process (``P`` or ``P.<name>`` for process id P); everything else is refused with a
reason. Queries and accepted labels are written to the
:class:`StateStore` (fsync'd) before they take effect, and replayed from it at start.
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import dataclass

import numpy as np

from pbrl.bus.schema import Choice, Label, PreferenceQuery, encode, label_value
from pbrl.bus.topics import owns_labeler
from reward_service.config import RewardServiceConfig
from reward_service.store import LABEL, LEASE, QUERY, StateStore

log = logging.getLogger(__name__)


@dataclass
class Lease:
    labeler: str
    expires_ns: int


@dataclass
class Answer:
    """What became of a label: ``refusal`` says why it was refused ("" when accepted); ``trainable``
    is the accepted (query, P[left ≻ right]), None for a refusal or a skip."""

    refusal: str = ""
    trainable: tuple[PreferenceQuery, float] | None = None
    reason: str = ""       # a refusal's counter slug where it has one ("source": another process's label)


def _sequence_number(query_id: str) -> int:
    """n of an id ``q<n>`` made by :meth:`QueryBook.next_ids`; -1 for any other id."""
    digits = query_id[1:]
    return int(digits) if query_id.startswith("q") and digits.isdigit() else -1


def _when(ns: int) -> str:
    return time.strftime("%H:%M:%S", time.localtime(ns / 1e9)) + f".{(ns // 1_000_000) % 1000:03d}"


class QueryBook:
    """``pending``: issued, unanswered queries in issue order; ``labeled``: accepted, trainable
    answers as (query, P[left ≻ right]) in arrival order. ``max_leases_per_labeler``: the live
    leases one labeler id may hold (0: no cap)."""

    def __init__(self, store: StateStore, clock=time.time_ns, max_leases_per_labeler: int = 0):
        self.store = store
        self.clock = clock
        self.max_leases_per_labeler = max_leases_per_labeler
        self.pending: dict[str, PreferenceQuery] = {}
        self.leases: dict[str, Lease] = {}
        self.closed: dict[str, str] = {}
        self.labeled: list[tuple[PreferenceQuery, float]] = []
        self.issued = 0
        self.answered = 0          # accepted answers, SKIP included
        self.skipped = 0
        self.refused = 0
        self.leases_expired = 0
        self.leases_withheld = 0   # pulls left without a query because their labeler held its cap
        self._replay()

    def _replay(self) -> None:
        for record in self.store.records:
            if record.kind == QUERY:
                q = record.message
                self.pending[q.query_id] = q
                # a repaired journal may lack a query: never hand its id out again
                self.issued = max(self.issued + 1, _sequence_number(q.query_id) + 1)
            elif record.kind == LEASE:
                lease = record.message
                if lease["q"] in self.pending:
                    self.leases[lease["q"]] = Lease(lease["l"], lease["exp"])
            elif record.kind == LABEL:
                label = record.message
                if label.query_id in self.pending:
                    self._close(label)
                else:
                    log.warning("journal: label for query %s that was never issued: ignored", label.query_id)

    # ------------------------------------------------------------------ issuing and leasing

    def add(self, queries: list[PreferenceQuery]) -> None:
        """Issue queries (made with ids from :meth:`next_ids`); durable when this returns."""
        self.store.append([(QUERY, encode(q)) for q in queries], sync=True)
        for q in queries:
            self.pending[q.query_id] = q
        self.issued += len(queries)

    def next_ids(self, n: int) -> list[str]:
        return [f"q{self.issued + i:07d}" for i in range(n)]

    def _live(self, qid: str, now: int) -> Lease | None:
        lease = self.leases.get(qid)
        return lease if lease is not None and lease.expires_ns > now else None

    @property
    def queue_length(self) -> int:
        """Queries waiting for a labeler (pending and not under a live lease)."""
        now = self.clock()
        return sum(1 for qid in self.pending if self._live(qid, now) is None)

    @property
    def leased(self) -> int:
        return len(self.pending) - self.queue_length

    def held_by(self, labeler: str) -> int:
        """Live leases ``labeler`` holds."""
        now = self.clock()
        return sum(1 for lease in self.leases.values() if lease.labeler == labeler and lease.expires_ns > now)

    def lease(self, labeler: str, lease_s: float) -> PreferenceQuery | None:
        """The oldest query no one holds, leased to ``labeler`` for ``lease_s`` seconds; None when
        every pending query is leased (or none is pending), or when ``labeler`` already holds
        ``max_leases_per_labeler`` live leases (counted in ``leases_withheld``)."""
        now = self.clock()
        for qid, q in self.pending.items():
            if self._live(qid, now) is None:
                if self.max_leases_per_labeler and self.held_by(labeler) >= self.max_leases_per_labeler:
                    self.leases_withheld += 1
                    return None
                expires = now + int(lease_s * 1e9)
                self.leases[qid] = Lease(labeler, expires)
                # not fsync'd: a lease lost to a power cut only makes the query available sooner
                self.store.append([(LEASE, json.dumps({"q": qid, "l": labeler, "exp": expires}).encode())],
                                  sync=False)
                out = PreferenceQuery()
                out.CopyFrom(q)
                out.lease_expires_ns = expires
                return out
        return None

    def release_expired(self) -> int:
        """Forget leases that ran out (their queries are back in the queue); returns how many."""
        now = self.clock()
        gone = [qid for qid, lease in self.leases.items() if lease.expires_ns <= now]
        for qid in gone:
            del self.leases[qid]
        self.leases_expired += len(gone)
        return len(gone)

    # ------------------------------------------------------------------ answers

    def answer(self, label: Label, labeler: str, source: str | None = None) -> Answer:
        """Accept ``label`` from ``labeler`` (the id of its topic ``labels/<labeler>``; durably; an
        empty ``label.labeler_id`` becomes ``labeler``), or refuse it with the reason. ``source``:
        the process that published it (``label.header.source_id``, stamped by its bus), which must
        be ``labeler``'s: ``labeler`` is ``source`` or ``<source>.<name>`` (None: not checked)."""
        if source is not None and not owns_labeler(source, labeler):
            self.refused += 1
            return Answer(refusal=(f"source: labels/{labeler} was published by process {source[:64]!r}, "
                                   f"and a process publishes only its own labeler ids (its process id "
                                   f"or <process id>.<name>); label as {labeler} from that process"),
                          reason="source")
        reason = self._refusal(label, labeler)
        if reason:
            self.refused += 1
            return Answer(refusal=reason)
        if not label.labeler_id:
            label.labeler_id = labeler
        self.store.append([(LABEL, encode(label))], sync=True)
        return Answer(trainable=self._close(label))

    def _refusal(self, label: Label, labeler: str) -> str:
        qid = label.query_id
        if label.labeler_id and label.labeler_id != labeler:
            return (f"labeler_id {label.labeler_id!r} does not match the topic labels/{labeler}: "
                    "publish on labels/<your labeler_id>")
        if qid in self.closed:
            return f"duplicate: query {qid} was already answered ({self.closed[qid]}); each query is accepted once"
        if qid not in self.pending:
            return f"unknown query id {qid!r}: this reward service never issued it (another run or service?)"
        if label.choice not in (Choice.LEFT, Choice.RIGHT, Choice.EQUAL, Choice.SKIP):
            return f"choice {Choice.Name(label.choice) if label.choice in Choice.values() else label.choice} " \
                   f"is not an answer: send LEFT, RIGHT, EQUAL or SKIP"
        lease = self.leases.get(qid)
        now = self.clock()
        if lease is None:
            return (f"query {qid} is not leased to {labeler}: its lease expired and it went back to the "
                    "queue (or it was never pulled); pull it again from queries/next/<labeler id>")
        if lease.expires_ns <= now:
            return (f"expired: the lease of {lease.labeler} on query {qid} ran out at {_when(lease.expires_ns)}; "
                    "the query went back to the queue; ask for a longer lease_s")
        if lease.labeler != labeler:
            return f"query {qid} is leased to {lease.labeler}, not {labeler} (your lease expired)"
        return ""

    def _close(self, label: Label) -> tuple[PreferenceQuery, float] | None:
        """Close the label's query; the trainable (query, value) it adds, None for a skip."""
        q = self.pending.pop(label.query_id)
        self.leases.pop(label.query_id, None)
        self.answered += 1
        value = label_value(label.choice)
        if value is None:
            self.skipped += 1
            self.closed[label.query_id] = f"skipped by {label.labeler_id}"
            return None
        self.closed[label.query_id] = f"{Choice.Name(label.choice)} by {label.labeler_id}"
        self.labeled.append((q, value))
        return q, value


def schedule_fraction(schedule: str, done: float, period: float, scale: float) -> float:
    """F(T): the fraction of a schedule's labels given by ``done`` env steps of its ``period``
    (both counted from first_round_steps): the integral of the schedule's rate over [0, T] divided
    by the integral over [0, period]. With x = T / period:

    - hyperbolic, rate 1/(1 + x):            F = ln(1 + x) / ln 2
    - inverse_quadratic, rate 1/(1 + x²):    F = arctan(x) / (π/4)
    - christiano, rate c/(T + c), c = scale: F = ln(1 + T/c) / ln(1 + period/c)

    (imitation's query schedules, rates over the fraction x of training; Christiano et al.'s
    labeling rate over env steps.) 0 at T = 0, 1 from T = period on."""
    if done <= 0:
        return 0.0
    if done >= period:
        return 1.0
    if schedule == "hyperbolic":
        return math.log1p(done / period) / math.log(2.0)
    if schedule == "inverse_quadratic":
        return math.atan(done / period) / (math.pi / 4)
    if schedule == "christiano":
        return math.log1p(done / scale) / math.log1p(period / scale)
    raise ValueError(f"no label schedule {schedule!r}")


class LabelBudget:
    """How many more queries may be issued now: the least of the total budget, the labels the
    schedule has given by the current env step, and ``budget_schedule``'s ceiling there; nothing
    before ``first_round_steps``, where round 1 begins (round r begins at first_round_steps +
    (r - 1) * round_every_steps). ``budget_schedule``'s env steps are absolute, not counted from it.

    ``label_schedule`` says what the schedule gives. "rounds": ``budget_per_round`` labels per
    round begun (the next round once one is answered without ``round_every_steps``). The others
    spread ``budget_total`` B over the period P = schedule_steps - first_round_steps:
    B0 = floor(initial_label_fraction * B) at first_round_steps, and by T env steps after it
    B0 + floor((B - B0) * F(T)) (:func:`schedule_fraction`); with ``round_every_steps`` each round
    gets its share of the period at its start (T = min(P, r * round_every_steps) in round r), without
    it the labels come as the steps do. ``budget_per_round`` belongs to "rounds" and is not used by
    the others. "rounds" also gives B0 at the start, on top of its rounds."""

    def __init__(self, cfg: RewardServiceConfig):
        self.total = cfg.budget_total
        self.per_round = cfg.budget_per_round
        self.every = cfg.round_every_steps
        self.first = cfg.first_round_steps
        self.schedule = np.asarray(cfg.budget_schedule, np.float64).reshape(-1, 2)
        self.label_schedule = cfg.label_schedule
        self.period = cfg.schedule_steps - cfg.first_round_steps
        self.scale = cfg.christiano_scale_steps
        self.initial = math.floor(cfg.initial_label_fraction * cfg.budget_total)

    def given(self, answered: int, env_steps: int) -> float:
        """The labels the label schedule has given by ``env_steps`` (``answered`` done), before the
        total and ``budget_schedule`` caps; 0 before first_round_steps."""
        if env_steps < self.first:
            return 0.0
        if self.label_schedule == "rounds":
            if not self.per_round:
                return float("inf")
            if self.every:
                rounds = (env_steps - self.first) // self.every + 1
            else:
                rounds = max(0, answered - self.initial) // self.per_round + 1
            return float(self.initial + rounds * self.per_round)
        done = env_steps - self.first
        if self.every:
            done = (done // self.every + 1) * self.every
        share = schedule_fraction(self.label_schedule, min(done, self.period), self.period, self.scale)
        # rounded down; the small margin keeps a share that is a whole number in exact arithmetic whole
        return float(self.initial + math.floor((self.total - self.initial) * share + 1e-9))

    def ceiling(self, answered: int, env_steps: int) -> float:
        if env_steps < self.first:
            return 0.0
        caps = [self.given(answered, env_steps)]
        if self.total:
            caps.append(self.total)
        if len(self.schedule):
            caps.append(float(np.floor(np.interp(env_steps, self.schedule[:, 0], self.schedule[:, 1]))))
        return min(caps)

    def room(self, issued_open: int, answered: int, env_steps: int) -> float:
        """Queries that may be issued now, given ``issued_open`` pending and ``answered`` done."""
        return max(0.0, self.ceiling(answered, env_steps) - answered - issued_open)

    def left(self, answered: int) -> float:
        return float(self.total - answered) if self.total else float("inf")
