"""The labeling page's annotators and the queries prepared for them.

Each annotator gives a name and labels as ``<labeler id>.<name>``: that id holds its own leases at
the reward service, so no query is shown to two annotators at once (a name is 1-32 of
``[A-Za-z0-9_-]``, nothing after it, not even a newline). A single supplier thread pulls
queries for every active annotator and renders them (the GL contexts live in that thread), keeping
``prefetch`` queries ready beyond the one on screen, so after the first query a person does not
wait for a render. A query whose env id pbrl cannot build never gets here (QueryDesk.pull refuses
it: an id like ``module:Env`` would import that module); one that cannot be rendered
(labeler/render.py: neither physics state nor a reset seed, an env that is not deterministic from
its seed and actions) is declined (SKIP) and the annotator's page is told why.
"""

from __future__ import annotations

import logging
import re
import secrets
import threading
import time
from collections import deque
from dataclasses import dataclass, field

from pbrl.bus.schema import Choice, PreferenceQuery
from pbrl.bus.session import Bus, BusClosed
from pbrl.process import StopSignal

from labeler.config import LabelerConfig
from labeler.queries import QueryDesk
from labeler.render import Clip, ClipRenderer

log = logging.getLogger(__name__)

_NAME = re.compile(r"[A-Za-z0-9_-]{1,32}")   # fullmatch: "$" would let a trailing newline in
_LEASE_MARGIN_NS = 5_000_000_000  # a prepared query this close to its lease's end is not shown


@dataclass
class Prepared:
    """A leased query with both clips rendered."""

    query: PreferenceQuery
    left: Clip
    right: Clip
    arrived_ns: int                  # wall clock when the pull returned it
    rendered_ns: int
    shown_at: float | None = None    # monotonic time of its first delivery to the page
    fetched: set = field(default_factory=set)  # the sides whose clip the page has fetched


@dataclass
class Annotator:
    name: str
    key: str
    labeler_id: str
    last_seen: float
    ready: deque = field(default_factory=deque)  # Prepared; ready[0] is on screen
    given: int = 0
    render_error: str = ""   # why the latest query meant for this page could not be shown; told once


class PageState:
    """The page's annotators, their prepared queries and the supplier thread that fills them."""

    def __init__(self, bus: Bus, cfg: LabelerConfig, base_id: str, stop: StopSignal):
        self.cfg = cfg
        self.base_id = base_id
        self.stop = stop
        self.queries = QueryDesk(bus)
        self.annotators: dict[str, Annotator] = {}   # by key
        self.cond = threading.Condition()
        self.render_errors = 0
        self._supplier = threading.Thread(target=self._supply, name="supplier", daemon=True)

    def start(self) -> None:
        self._supplier.start()

    def close(self) -> None:
        """Join the threads that call into zenoh before the bus closes (``stop`` is set)."""
        self._supplier.join(timeout=5.0)
        self.queries.close()

    def join(self, name: str, key: str | None) -> Annotator:
        if not _NAME.fullmatch(name or ""):
            raise ValueError("name must be 1-32 letters, digits, '-' or '_'")
        now = time.monotonic()
        with self.cond:
            if key and key in self.annotators and self.annotators[key].name == name:
                self.annotators[key].last_seen = now
                return self.annotators[key]
            for other in self.annotators.values():
                if other.name == name:
                    raise PermissionError(f"the name {name!r} is in use on another page: pick another")
            a = Annotator(name, secrets.token_urlsafe(16), f"{self.base_id}.{name}", now)
            self.annotators[a.key] = a
            self.cond.notify_all()
            return a

    def annotator(self, key: str) -> Annotator:
        with self.cond:
            a = self.annotators.get(key or "")
            if a is None:
                raise LookupError("unknown annotator key: join again with your name")
            a.last_seen = time.monotonic()
            return a

    def current(self, a: Annotator, wait_s: float) -> Prepared | None:
        """The query on the annotator's screen, waiting up to ``wait_s`` for one to be ready."""
        deadline = time.monotonic() + wait_s
        with self.cond:
            while True:
                while a.ready and a.ready[0].shown_at is None and \
                        a.ready[0].query.lease_expires_ns - time.time_ns() < _LEASE_MARGIN_NS:
                    a.ready.popleft()  # its lease runs out: the service gives it to someone else
                    self.cond.notify_all()
                if a.ready:
                    item = a.ready[0]
                    if item.shown_at is None:
                        item.shown_at = time.monotonic()
                    return item
                left = deadline - time.monotonic()
                if left <= 0 or self.stop.is_set():
                    return None
                self.cond.wait(min(left, 0.5))
                a.last_seen = time.monotonic()

    def answer(self, a: Annotator, query_id: str, choice: int) -> dict:
        with self.cond:
            if not a.ready or a.ready[0].query.query_id != query_id or a.ready[0].shown_at is None:
                raise LookupError(f"query {query_id!r} is not the one on your screen: reload the page")
            item = a.ready.popleft()
            self.cond.notify_all()
        self.queries.answer(a.labeler_id, "human", item.query, choice,
                            time.monotonic() - item.shown_at)
        ack = self.queries.wait_ack(a.labeler_id, query_id, self.cfg.ack_timeout_s)
        if ack is None:
            return {"accepted": None,
                    "reason": f"no answer from the reward service within {self.cfg.ack_timeout_s:g} s"}
        if ack.accepted and choice != Choice.SKIP:
            with self.cond:
                a.given += 1
        return {"accepted": ack.accepted, "reason": ack.reason}

    def progress(self, a: Annotator) -> dict:
        p = self.queries.progress
        return {"given": a.given, "labels_total": p.labels_total if p else None,
                "queue_length": p.queue_length if p else None,
                "budget_total": p.budget_total if p else None}

    def _needy(self) -> Annotator | None:
        """The active annotator with the fewest queries ready, if any has fewer than it should."""
        now = time.monotonic()
        with self.cond:
            for key in [k for k, a in self.annotators.items() if now - a.last_seen > self.cfg.idle_s]:
                log.info("annotator %s left (idle %.0f s)", self.annotators[key].name, self.cfg.idle_s)
                del self.annotators[key]  # its leases run out at the service
            # render ahead only once the page has the clips on screen: a render running while the
            # page switches to the next pair would slow that switch down (2 cores, one GIL)
            short = [a for a in self.annotators.values()
                     if not a.ready or (len(a.ready) < 1 + self.cfg.prefetch
                                        and len(a.ready[0].fetched) == 2)]
            return min(short, key=lambda a: len(a.ready)) if short else None

    def _supply(self) -> None:
        renderer = ClipRenderer(self.cfg.width, self.cfg.height, self.cfg.shadows,
                                self.cfg.reflections, self.cfg.jpeg_quality)
        try:
            while not self.stop.is_set():
                a = self._needy()
                if a is None:
                    with self.cond:
                        self.cond.wait(0.2)
                    continue
                query = self.queries.pull(a.labeler_id, self.cfg.human_lease_s, self.cfg.query_timeout_s)
                if query is None:
                    self.stop.wait(self.cfg.poll_s)
                    continue
                arrived = time.time_ns()
                try:
                    left = renderer.render(query.env_id, query.left)
                    right = renderer.render(query.env_id, query.right)
                except Exception as exc:  # one bad query must not end the supplier
                    self._decline(a, query, exc)
                    continue
                with self.cond:
                    if a.key in self.annotators:
                        a.ready.append(Prepared(query, left, right, arrived, time.time_ns()))
                        self.cond.notify_all()
        except BusClosed:
            pass
        finally:
            renderer.close()

    def _decline(self, a: Annotator, query: PreferenceQuery, exc: Exception) -> None:
        """Answer SKIP for a query that cannot be rendered, so the service moves it on, and tell
        the annotator's page why."""
        self.render_errors += 1
        log.warning("declining query %s: cannot render it: %s", query.query_id, exc,
                    exc_info=not isinstance(exc, ValueError))
        with self.cond:
            a.render_error = f"query {query.query_id} could not be shown (skipped): {exc}"
        self.queries.answer(a.labeler_id, "human", query, Choice.SKIP, 0.0)
