"""The labeler's side of the query protocol with the reward service.

    desk = QueryDesk(bus)
    query = desk.pull("labeler-oracle", lease_s=30)     # PreferenceQuery or None
    desk.answer("labeler-oracle", "oracle", query, Choice.LEFT, response_time_s=0.01)
    ack = desk.wait_ack("labeler-oracle", query.query_id, timeout=5)

Pull: ``queries/next/<ID>?lease_s=S`` returns one query leased to ID until
``lease_expires_ns`` (the service caps S at its max_lease_s), or nothing. Answer: a Label on
``labels/<ID>``; the service acks it on ``acks/<ID>`` (accepted once per query, or refused with a
reason), with its progress counts. Every key names the labeler, so a router's access control can
bind them to the labeler process's identity: a desk's labeler ids are its bus's process id ``P``
or ``P.<name>`` (the human page's annotators), and it subscribes only to their acks.
With ``acks_file``, every accepted ack a caller waited for is appended to it as a JSON line: the
labeler's own record of what the service confirmed, independent of the run's log.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from dataclasses import dataclass

from pbrl.bus.session import CACHE_SMALL, Bus, BusClosed, Publisher
from pbrl.bus.schema import Label, LabelAck, PreferenceQuery
from pbrl.bus.topics import check_name, owns_labeler
from pbrl.bus.validate import check_query

log = logging.getLogger(__name__)

_UNCLAIMED_ACKS = 1024
_POLL_MIN_S, _POLL_MAX_S = 1e-4, 5e-3   # the ack reader's pause while idle


@dataclass
class Progress:
    labels_total: int = 0
    queue_length: int = 0
    budget_total: int = 0


class QueryDesk:
    """Pulls queries, publishes labels and collects acks for one or more labeler ids of its bus's
    process: ``bus.process_id`` itself or ``<bus.process_id>.<name>``."""

    def __init__(self, bus: Bus, acks_file: str | None = None):
        self.bus = bus
        self._accepted = open(acks_file, "a", buffering=1) if acks_file else None
        self.progress: Progress | None = None  # from the latest ack of any labeler
        self._publishers: dict[str, Publisher] = {}
        self._acks: dict[tuple[str, str], LabelAck] = {}
        self._cond = threading.Condition()
        self._closing = threading.Event()
        # subscribed before any label goes out, so no ack can come back unseen; only this
        # process's own acks: acks/<process id> and acks/<process id>.<name>
        pid = bus.process_id
        self._subscriptions = [bus.subscribe(bus.topics.acks(pid), LabelAck),
                               bus.subscribe(bus.topics.acks_of_names(pid), LabelAck)]
        self._reader = threading.Thread(target=self._read_acks, name="acks", daemon=True)
        self._reader.start()

    def check_labeler(self, labeler_id: str) -> str:
        """``labeler_id`` if it is this process's (``P`` or ``P.<name>``, P the bus's process id);
        ValueError otherwise."""
        check_name("labeler id", labeler_id)
        pid = self.bus.process_id
        if not owns_labeler(pid, labeler_id):
            raise ValueError(f"labeler id {labeler_id!r} is not this process's: a labeler id is the "
                             f"process id {pid!r} or {pid}.<name>, so that its keys (queries/next/<id>, "
                             f"labels/<id>, acks/<id>) name the process that uses them")
        return labeler_id

    def pull(self, labeler_id: str, lease_s: float, timeout: float = 5.0) -> PreferenceQuery | None:
        self.check_labeler(labeler_id)
        replies = self.bus.query(self.bus.topics.queries_next(labeler_id), PreferenceQuery,
                                 parameters=f"lease_s={lease_s:g}",
                                 timeout=timeout, check=check_query)
        if len(replies) > 1:
            log.warning("queries/next: %d replies to one pull (more than one reward service?); "
                        "answering the first", len(replies))
        return replies[0].msg if replies else None

    def answer(self, labeler_id: str, teacher: str, query: PreferenceQuery, choice: int,
               response_time_s: float) -> Label:
        self.check_labeler(labeler_id)
        label = Label(query_id=query.query_id, labeler_id=labeler_id, teacher=teacher,
                      choice=choice, model_version=query.model_version,
                      response_time_s=response_time_s)
        with self._cond:
            pub = self._publishers.get(labeler_id)
            if pub is None:
                pub = self._publishers[labeler_id] = self.bus.publisher(self.bus.topics.labels(labeler_id), cache=CACHE_SMALL)
        pub.put(label)
        return label

    def wait_ack(self, labeler_id: str, query_id: str, timeout: float) -> LabelAck | None:
        deadline = time.monotonic() + timeout
        with self._cond:
            while (labeler_id, query_id) not in self._acks:
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(left)
            ack = self._acks.pop((labeler_id, query_id))
        if ack.accepted and self._accepted is not None:
            self._accepted.write(json.dumps({"labeler_id": labeler_id, "query_id": query_id,
                                             "labels_total": ack.labels_total}) + "\n")
        return ack

    def _read_acks(self) -> None:
        pause = _POLL_MIN_S
        try:
            while not self._closing.is_set():
                got = [rec for sub in self._subscriptions for rec in sub.drain(64)]
                if not got:  # two subscriptions: poll both, backing off while idle
                    self._closing.wait(pause)
                    pause = min(2 * pause, _POLL_MAX_S)
                    continue
                pause = _POLL_MIN_S
                with self._cond:
                    for rec in got:
                        self._take_ack(rec.msg)
                    self._cond.notify_all()
        except BusClosed:
            pass

    def _take_ack(self, ack: LabelAck) -> None:
        self.progress = Progress(ack.labels_total, ack.queue_length, ack.budget_total)
        if ack.labeler_id in self._publishers:
            self._acks[(ack.labeler_id, ack.query_id)] = ack
            if len(self._acks) > _UNCLAIMED_ACKS:  # acks nobody waited for
                self._acks.pop(next(iter(self._acks)))

    def close(self) -> None:
        """Stop reading acks; call before the bus closes (a thread inside zenoh while the
        interpreter exits aborts the process)."""
        self._closing.set()
        self._reader.join(timeout=2.0)
