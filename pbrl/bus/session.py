"""The zenoh session helper every pbrl process uses.

    with Bus(BusConfig(), run_id="run-1", role="actor", process_id="actor-0") as bus:
        chunks = bus.publisher(bus.topics.traj("actor-0"))
        chunks.put(chunk)                       # stamps the header, encodes, sends
        weights = bus.subscribe(bus.topics.policy_weights, PolicyWeights)
        got = weights.get(timeout=1.0)          # Received(key, msg) or None

Zenoh delivers into bounded channels (FIFO: a full channel blocks zenoh, which pushes back on
the sender; ring: the oldest sample is dropped). Python never runs inside zenoh's threads, so
nothing here can block them while holding the GIL or call back into zenoh.

A process that subscribes (FIFO) to keys it also publishes on must not block on its own full
channel: create its Bus with ``loopback=False`` (its messages go to other processes only).
"""

from __future__ import annotations

import json
import logging
import os
import socket
import threading
import time
from dataclasses import dataclass
from typing import Callable, Generic, TypeVar

import zenoh
import zenoh.ext
from google.protobuf.message import Message

from pbrl.config import BusConfig, ConfigError
from pbrl.bus.schema import (
    MessageError,
    ProcessStatus,
    decode,
    encode,
    new_incarnation,
    stamp,
)
from pbrl.bus.topics import Topics, check_name
from pbrl.bus.validate import Refused, Refusals, RoleFailure

log = logging.getLogger(__name__)

M = TypeVar("M", bound=Message)

_POLL_MIN_S = 50e-6
_POLL_MAX_S = 2e-3
MISS_HEARTBEAT_S = 1.0  # a cached publisher's last sequence number goes out this often, if it changed
# Publisher caches (``Bus.publisher(cache=...)``) hold about 10 s of a normal run, what a recorder
# restart (1-5 s) needs to fetch back. Every publisher is a cached (zenoh.ext advanced) one: the
# recorder's advanced subscriber lost samples of plain publishers under load (zenoh 1.10.2).
CACHE_DEFAULT = 16   # status, metrics, flow credits: small and infrequent
CACHE_CHUNKS = 128   # trajectory chunks, 10-40 KB each, up to ~500 a minute per actor
CACHE_SMALL = 512    # labels, acks and issued queries: small, but a round comes in a burst
CACHE_MODELS = 16    # policy weights and reward models


def tls_settings(cfg: BusConfig, role: str, process_id: str) -> dict:
    """zenoh's ``transport/link/tls`` keys for ``role``/``process_id``'s own certificate in
    ``cfg.certs`` (pbrl.security.certs): mutual TLS, the router's name checked on connect."""
    from pbrl.security.certs import ca_path, cert_paths

    cert, key = cert_paths(cfg.certs, role, process_id)
    for path in (ca_path(cfg.certs), cert, key):
        if not path.exists():
            raise ConfigError(f"certs {cfg.certs}: {path} is missing: issue {role}/{process_id}'s "
                              f"certificate with `pbrl certs issue {cfg.certs} --role {role} "
                              f"--id {process_id}` (the CA: `pbrl certs init {cfg.certs}`)")
    if cfg.mode == "peer":
        raise ConfigError("certs: run in client mode (peers open links to each other that the "
                          "router's access control never sees)")
    for endpoint in [*cfg.connect, *cfg.listen]:
        if not endpoint.startswith("tls/"):
            raise ConfigError(f"certs: endpoint {endpoint!r} is not TLS: use tls/HOST:PORT")
    side = "listen" if cfg.mode == "router" else "connect"
    return {"root_ca_certificate": str(ca_path(cfg.certs).resolve()),
            f"{side}_certificate": str(cert.resolve()), f"{side}_private_key": str(key.resolve()),
            "enable_mtls": True, "verify_name_on_connect": True}


def open_session(cfg: BusConfig, role: str = "", process_id: str = "",
                 extra: dict | None = None) -> zenoh.Session:
    """Open a zenoh session from a BusConfig (multicast scouting off unless asked for), as
    ``role``/``process_id``'s certificate when ``cfg.certs`` names a certificate folder;
    ``extra``: more zenoh keys (the router's access control)."""
    if cfg.zenoh_config:
        try:
            conf = zenoh.Config.from_file(cfg.zenoh_config)
        except zenoh.ZError as exc:
            raise ConfigError(f"zenoh_config {cfg.zenoh_config}: {exc}") from None
    else:
        conf = zenoh.Config()
    for key, value in cfg.to_zenoh_json().items():
        if key.endswith("endpoints") and not value and cfg.zenoh_config:
            continue  # keep the file's endpoints unless flags name some
        conf.insert_json5(key, json.dumps(value))
    if cfg.certs:
        conf.insert_json5("transport/link/tls", json.dumps(tls_settings(cfg, role, process_id)))
    for key, value in (extra or {}).items():
        conf.insert_json5(key, json.dumps(value))
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        raise ConfigError(f"cannot open a zenoh session ({cfg}): {exc}") from None


@dataclass
class Received(Generic[M]):
    key: str
    msg: M


class Inbox:
    """A bounded channel of raw zenoh samples (or queries) with a timeout on ``get``."""

    def __init__(self, session: zenoh.Session, entity):
        self._session = session
        self._entity = entity

    def get(self, timeout: float | None = None):
        """Next item, or None after ``timeout`` seconds (None: wait until the bus closes)."""
        item = self._try()
        if item is not None or timeout == 0:
            return item
        deadline = None if timeout is None else time.monotonic() + timeout
        pause = _POLL_MIN_S
        while True:
            time.sleep(pause)
            item = self._try()
            if item is not None:
                return item
            if deadline is not None and time.monotonic() >= deadline:
                return None
            pause = min(pause * 2, _POLL_MAX_S)

    def drain(self, limit: int) -> list:
        items = []
        while len(items) < limit:
            item = self._try()
            if item is None:
                break
            items.append(item)
        return items

    def _try(self):
        try:
            item = self._entity.try_recv()
        except zenoh.ZError:
            item = None
        if item is None and self._session.is_closed():
            raise BusClosed("the bus session is closed")
        return item

    def close(self) -> None:
        try:
            self._entity.undeclare()
        except zenoh.ZError:
            pass


class BusClosed(RoleFailure):
    """The session closed while a process was still reading from it."""


class Subscription(Generic[M]):
    """Typed subscriber: ``get`` returns Received(key, msg). A payload over the bus's size cap,
    one that does not decode, or one that ``check(msg, key)`` refuses is counted in the bus's
    :class:`~pbrl.bus.validate.Refusals` and logged, never raised into the caller's loop."""

    def __init__(self, inbox: Inbox, cls: type[M], refusals: Refusals, max_bytes: int,
                 check: Callable[[M, str], None] | None = None):
        self.inbox = inbox
        self.cls = cls
        self.refusals = refusals
        self.max_bytes = max_bytes
        self.check = check

    def get(self, timeout: float | None = None) -> Received[M] | None:
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            sample = self.inbox.get(left)
            if sample is None:
                return None
            got = self._decode(sample)
            if got is not None:
                return got
            if deadline is not None and time.monotonic() >= deadline:
                return None

    def drain(self, limit: int = 1 << 30) -> list[Received[M]]:
        out = []
        for sample in self.inbox.drain(limit):
            got = self._decode(sample)
            if got is not None:
                out.append(got)
        return out

    def _decode(self, sample) -> Received[M] | None:
        key = str(sample.key_expr)
        try:
            payload = sample.payload
            if len(payload) > self.max_bytes:
                raise Refused(key, "too_big", f"payload of {len(payload)} bytes is over "
                                              f"max_message_bytes {self.max_bytes}")
            msg = decode(payload.to_bytes(), self.cls, key)
            if self.check is not None:
                self.check(msg, key)
            return Received(key, msg)
        except MessageError as exc:
            self.refusals.refuse(exc, key)
        except Exception as exc:  # a check that failed on input it did not foresee
            self.refusals.error(key, exc)
        return None

    def close(self) -> None:
        self.inbox.close()


class Publisher:
    """Stamps each message with run, source, incarnation and this topic's next sequence number."""

    def __init__(self, bus: "Bus", key: str, reliable: bool, block: bool, cache: int = 0):
        self.key = key
        self._bus = bus
        options = dict(
            allowed_destination=None if bus.loopback else zenoh.Locality.REMOTE,
            congestion_control=(
                zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
            ),
            reliability=zenoh.Reliability.RELIABLE if reliable else zenoh.Reliability.BEST_EFFORT,
        )
        if cache:
            # zenoh.ext keeps the last ``cache`` samples for subscribers that join late or miss
            # some (a restarted recorder); plain subscribers receive its samples as usual.
            self._pub = zenoh.ext.declare_advanced_publisher(
                bus.session, key, **options,
                cache=zenoh.ext.CacheConfig(cache, replies_config=zenoh.ext.RepliesConfig(
                    congestion_control=zenoh.CongestionControl.BLOCK)),
                sample_miss_detection=zenoh.ext.MissDetectionConfig(
                    heartbeat=None, sporadic_heartbeat=MISS_HEARTBEAT_S),
                publisher_detection=True,
            )
        else:
            self._pub = bus.session.declare_publisher(key, **options)
        self.seq = 0
        self._lock = threading.Lock()

    def put(self, msg: Message) -> bytes:
        """Send ``msg``; returns the bytes sent (the same bytes the recorder logs)."""
        with self._lock:
            stamp(msg.header, self._bus.run_id, self._bus.process_id, self.seq, self._bus.incarnation)
            payload = encode(msg)
            self._pub.put(payload)
            self.seq += 1
        return payload

    def put_raw(self, payload: bytes) -> None:
        """Send bytes as they are (replay, or tests of bad input)."""
        self._pub.put(payload)

    def close(self) -> None:
        try:
            self._pub.undeclare()
        except zenoh.ZError:
            pass


class Bus:
    """One process's membership of a run: a zenoh session, its liveliness token
    ``status/<role>/<id>``, and typed publishers, subscribers, queryables and queries."""

    def __init__(self, cfg: BusConfig, run_id: str, role: str, process_id: str,
                 announce: bool = True, loopback: bool = True):
        self.cfg = cfg
        self.run_id = check_name("run id", run_id)
        self.role = check_name("role", role)
        self.process_id = check_name("process id", process_id)
        self.topics = Topics(run_id)
        self.incarnation = new_incarnation()
        self.loopback = loopback
        self.refusals = Refusals()   # what this process refused of the bus's input, by reason
        self.session = open_session(cfg, role, process_id)
        self._closed = False
        self._reply_seq = 0
        self._status_pub = self.publisher(self.topics.status(role, process_id))
        self._token = None
        if announce:
            self.announce()

    def announce(self) -> bytes:
        """Declare the liveliness token and report RUNNING (returns the status bytes sent). A
        process that must be subscribed before others talk to it (the recorder) creates the Bus
        with announce=False, subscribes, then calls this."""
        key = self.topics.status(self.role, self.process_id)
        self._token = self.session.liveliness().declare_token(key)
        return self.status(ProcessStatus.RUNNING)

    # -- publishing

    def publisher(self, key: str, *, reliable: bool = True, block: bool = True,
                  cache: int = CACHE_DEFAULT) -> Publisher:
        """``cache``: keep this many of the last messages for late subscribers to fetch (what a
        restarted recorder missed); 0 = a plain zenoh publisher."""
        return Publisher(self, key, reliable, block, cache)

    def status(self, state: int, detail: str = "", **info: str) -> bytes:
        msg = ProcessStatus(
            role=self.role, state=state, pid=os.getpid(), hostname=socket.gethostname(),
            detail=detail,
        )
        msg.info.update({k: str(v) for k, v in info.items()})
        return self._status_pub.put(msg)

    # -- receiving

    def inbox(self, key: str, capacity: int = 256, ring: bool = False) -> Inbox:
        """Raw samples of ``key``. FIFO (default) pushes back on senders when full; a ring
        drops the oldest sample instead."""
        handler = (zenoh.handlers.RingChannel if ring else zenoh.handlers.FifoChannel)(capacity)
        return Inbox(self.session, self.session.declare_subscriber(key, handler))

    def subscribe(self, key: str, cls: type[M], capacity: int = 256, ring: bool = False,
                  check: Callable[[M, str], None] | None = None) -> Subscription[M]:
        """Decoded messages of ``key``; ``check(msg, key)`` (a :mod:`pbrl.bus.validate` check) refuses
        the ones a role must not use."""
        return Subscription(self.inbox(key, capacity, ring), cls, self.refusals,
                            self.cfg.max_message_bytes, check)

    def serve(self, key: str, capacity: int = 64) -> Inbox:
        """A queryable on ``key``; ``get`` returns zenoh.Query objects to answer with :meth:`reply`."""
        return Inbox(self.session, self.session.declare_queryable(key, zenoh.handlers.FifoChannel(capacity)))

    def reply(self, query: zenoh.Query, msg: Message) -> None:
        stamp(msg.header, self.run_id, self.process_id, self._reply_seq, self.incarnation)
        self._reply_seq += 1
        query.reply(query.key_expr, encode(msg))

    def query(
        self, key: str, cls: type[M], request: Message | None = None, timeout: float = 5.0,
        parameters: str = "", check: Callable[[M, str], None] | None = None,
    ) -> list[Received[M]]:
        """Ask every queryable on ``key``; returns their decoded replies (maybe none) that
        ``check`` does not refuse."""
        payload = None
        if request is not None:
            stamp(request.header, self.run_id, self.process_id, self._reply_seq, self.incarnation)
            self._reply_seq += 1
            payload = encode(request)
        selector = f"{key}?{parameters}" if parameters else key
        out = []
        for reply in self.session.get(selector, payload=payload, timeout=timeout):
            if reply.ok is None:
                log.warning("query %s: error reply %s", key, reply.err.payload.to_bytes()[:200])
                continue
            sample_key = str(reply.ok.key_expr)
            with self.refusals.guard(sample_key):
                msg = decode(reply.ok.payload.to_bytes(), cls, sample_key)
                if check is not None:
                    check(msg, sample_key)
                out.append(Received(sample_key, msg))
        return out

    def members(self, role: str = "*") -> list[str]:
        """Live processes by liveliness token: keys ``pbrl/<run>/status/<role>/<id>``."""
        replies = self.session.liveliness().get(self.topics.status(role, "*"), timeout=2.0)
        return sorted(str(r.ok.key_expr) for r in replies if r.ok is not None)

    # -- lifetime

    def close(self, state: int = ProcessStatus.STOPPED, detail: str = "") -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self.status(state, detail)
            if self._token is not None:
                self._token.undeclare()
        except zenoh.ZError:
            pass
        self.session.close()

    def __enter__(self) -> "Bus":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        failed = exc_type is not None and not issubclass(exc_type, (KeyboardInterrupt, BusClosed))
        self.close(ProcessStatus.FAILED if failed else ProcessStatus.STOPPED, repr(exc) if failed else "")
