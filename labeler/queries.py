"""The labeler's side of the query protocol with the reward service.

    desk = QueryDesk(bus)
    query = desk.pull("labeler-oracle", lease_s=30)     # PreferenceQuery or None
    desk.answer("labeler-oracle", "oracle", query, Choice.LEFT, response_time_s=0.01)
    ack = desk.wait_ack("labeler-oracle", query.query_id, timeout=5)

Pull: ``queries/next?labeler=ID&lease_s=S`` returns one query leased to ID until
``lease_expires_ns``, or nothing. Answer: a Label on ``labels/<ID>``; the service acks it on
``acks/<ID>`` (accepted once per query, or refused with a reason), with its progress counts.
With ``acks_file``, every accepted ack a caller waited for is appended to it as a JSON line: the
labeler's own record of what the service confirmed, independent of the run's log.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from dataclasses import dataclass

from pbrl.bus import CACHE_SMALL, Bus, BusClosed, Publisher
from pbrl.schema import Label, LabelAck, PreferenceQuery
from pbrl.validate import check_query

log = logging.getLogger(__name__)

_UNCLAIMED_ACKS = 1024


@dataclass
class Progress:
    labels_total: int = 0
    queue_length: int = 0
    budget_total: int = 0


class QueryDesk:
    """Pulls queries, publishes labels and collects acks for one or more labeler ids."""

    def __init__(self, bus: Bus, acks_file: str | None = None):
        self.bus = bus
        self._accepted = open(acks_file, "a", buffering=1) if acks_file else None
        self.progress: Progress | None = None  # from the latest ack of any labeler
        self._publishers: dict[str, Publisher] = {}
        self._acks: dict[tuple[str, str], LabelAck] = {}
        self._cond = threading.Condition()
        self._closing = threading.Event()
        # subscribed before any label goes out, so no ack can come back unseen
        self._subscription = bus.subscribe(bus.topics.acks_all, LabelAck)
        self._reader = threading.Thread(target=self._read_acks, name="acks", daemon=True)
        self._reader.start()

    def pull(self, labeler_id: str, lease_s: float, timeout: float = 5.0) -> PreferenceQuery | None:
        replies = self.bus.query(self.bus.topics.queries_next, PreferenceQuery,
                                 parameters=f"labeler={labeler_id}&lease_s={lease_s:g}",
                                 timeout=timeout, check=check_query)
        if len(replies) > 1:
            log.warning("queries/next: %d replies to one pull (more than one reward service?); "
                        "answering the first", len(replies))
        return replies[0].msg if replies else None

    def answer(self, labeler_id: str, teacher: str, query: PreferenceQuery, choice: int,
               response_time_s: float) -> Label:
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
        try:
            while not self._closing.is_set():
                got = self._subscription.get(timeout=0.2)
                if got is None:
                    continue
                ack = got.msg
                with self._cond:
                    self.progress = Progress(ack.labels_total, ack.queue_length, ack.budget_total)
                    if ack.labeler_id in self._publishers:
                        self._acks[(ack.labeler_id, ack.query_id)] = ack
                        if len(self._acks) > _UNCLAIMED_ACKS:  # acks nobody waited for
                            self._acks.pop(next(iter(self._acks)))
                        self._cond.notify_all()
        except BusClosed:
            pass

    def close(self) -> None:
        """Stop reading acks; call before the bus closes (a thread inside zenoh while the
        interpreter exits aborts the process)."""
        self._closing.set()
        self._reader.join(timeout=2.0)
