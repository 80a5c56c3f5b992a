"""The recorder: writes every message of a run to its MCAP log.

``pbrl record --run RUN --out DIR/log.mcap`` subscribes to ``pbrl/<RUN>/**`` through a blocking
FIFO (a slow disk pushes back on the publishers instead of losing messages), registers one
protobuf schema per message type and one channel per key, and writes zstd chunks of about
256 KiB. Finished chunks go straight to the file descriptor, and an open chunk is closed after
``flush_interval_s``, so a killed recorder loses at most the chunk it had open.

The log is never truncated: each recorder writes a new segment (``log.mcap``, then ``log.1.mcap``,
...; :mod:`pbrl.log.reader` reads them as one). A restarted recorder first makes the earlier
segments readable (``pbrl log recover``), then subscribes with zenoh.ext's history: the
publishers' caches (``Bus.publisher(cache=...)``) send it what was published while no recorder
ran, and what an earlier segment already holds is not written again.

A gap or a duplicate in a source's sequence numbers is counted and logged (across a restart too:
the count starts from the earlier segments' last seqs), gaps per source also in the recorder's
metrics (``gaps/<source>`` on metrics/recorder), with ``missed``: what zenoh found missing and no
cache could send any more. A payload that does not decode is still written, raw, on a channel of
its own (``<key>#undecodable``), and counted.

A full disk: a reserve file kept beside the log is deleted so that the open chunk and the index
still fit, the segment is finished, the recorder reports FAILED with where the log ends and exits
with EXIT_STOP_RUN (the run cannot go on unrecorded).
"""

from __future__ import annotations

import argparse
import errno
import json
import logging
import os
import signal
import socket
import threading
import time
from dataclasses import dataclass, field
from importlib import metadata as importlib_metadata
from pathlib import Path

import zenoh
import zenoh.ext
from google.protobuf.message import Message
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import build_file_descriptor_set

from pbrl.bus.session import Bus, BusClosed, Inbox
from pbrl.config import BusConfig, add_bus_arguments, bus_config_from_args, load_yaml
from pbrl.log.reader import (
    CHUNK_SIZE, UNDECODABLE_SUFFIX, LogReader, first_segment, iso_time, next_segment,
    recover_segments, segments,
)
from pbrl.process import EXIT_STOP_RUN
from pbrl.bus.schema import Header, MessageError, Metrics, ProcessStatus, decode, decode_any
from pbrl.bus.topics import schema_for
from pbrl.bus.validate import ThrottledLog, source_name, topic_kind

log = logging.getLogger(__name__)
_throttled = ThrottledLog(log)
MAX_GAP_SOURCES = 256

PROFILE = "pbrl"
# room kept on the log's disk for finishing the segment when the disk fills: the open chunk (a
# message bigger than a chunk is written alone) and the index
DISK_RESERVE_BYTES = 8 << 20
_DISK_FULL_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)
_RECORD_OVERHEAD = 9  # opcode and length of every MCAP record
VERSIONED_PACKAGES = (
    "pbrl", "torch", "torchrl", "tensordict", "gymnasium", "mujoco", "eclipse-zenoh", "mcap",
    "mcap-protobuf-support", "protobuf", "numpy",
)


def package_versions() -> dict[str, str]:
    out = {}
    for name in VERSIONED_PACKAGES:
        try:
            out[name] = importlib_metadata.version(name)
        except importlib_metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


class DiskFull(RuntimeError):
    """The log's disk is full: the segment was finished in the reserve, nothing more fits."""


class _DirectFile:
    """Unbuffered file for mcap's Writer: every record it writes reaches the kernel at once, so a
    SIGKILL cannot lose a finished chunk sitting in a Python buffer.

    It never opens an existing file (O_EXCL): recorded data is never truncated. When the disk
    fills it cuts the failed write back, deletes ``reserve`` and writes again; ``disk_full``
    then says why, and the writer must finish the file."""

    def __init__(self, path: Path, reserve: Path | None = None, reserve_bytes: int = 0):
        self.reserve = reserve
        self.disk_full = ""
        if reserve is not None:
            try:
                fd = os.open(reserve, os.O_WRONLY | os.O_CREAT, 0o644)
                try:
                    os.posix_fallocate(fd, 0, reserve_bytes)
                finally:
                    os.close(fd)
            except OSError as exc:
                if exc.errno in _DISK_FULL_ERRNOS:
                    raise DiskFull(f"no room for the log's {reserve_bytes}-byte reserve "
                                   f"{reserve}: {exc.strerror}") from None
                raise
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        self._pos = 0

    def write(self, data) -> int:
        start = self._pos
        try:
            self._write_all(data)
        except OSError as exc:
            if exc.errno not in _DISK_FULL_ERRNOS or self.reserve is None or self.disk_full:
                raise
            os.ftruncate(self._fd, start)  # no half record before the footer
            os.lseek(self._fd, start, os.SEEK_SET)
            self._pos = start
            self.release_reserve()
            self.disk_full = exc.strerror or str(exc)
            self._write_all(data)
        return len(data)

    def _write_all(self, data) -> None:
        view = memoryview(data)
        while view:
            n = os.write(self._fd, view)
            view = view[n:]
            self._pos += n

    def release_reserve(self) -> None:
        if self.reserve is not None:
            self.reserve.unlink(missing_ok=True)
            self.reserve = None

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        pass

    def fsync(self) -> None:
        os.fsync(self._fd)

    def close(self) -> None:
        os.close(self._fd)


@dataclass
class SequenceTracker:
    """Per (topic, source, incarnation): the next sequence number expected.

    A hole after a stream's first recorded message is a gap; a stream whose first recorded
    message is not seq 0 began before the recorder listened (``before_start``). A restarted
    recorder continues from the earlier segments' last seqs (:meth:`continue_from`)."""

    gaps: int = 0          # messages missing between recorded ones
    duplicates: int = 0    # messages seen again or out of order
    before_start: int = 0  # messages sent before the recorder subscribed
    already_logged: int = 0  # messages an earlier segment holds, sent again from a cache
    gaps_by_source: dict = field(default_factory=dict)
    _next: dict = field(default_factory=dict)
    _logged: dict = field(default_factory=dict)  # stream -> last seq in the earlier segments

    def continue_from(self, last_logged: dict) -> None:
        self._logged = dict(last_logged)
        self._next = {stream: seq + 1 for stream, seq in last_logged.items()}

    def observe(self, topic: str, header: Header) -> bool:
        """Counts the message; False for one an earlier segment of the log already holds."""
        stream = (topic, header.source_id, header.incarnation)
        seq = header.seq
        if seq <= self._logged.get(stream, -1):
            self.already_logged += 1
            return False
        expected = self._next.get(stream)
        if expected is None:
            if seq > 0:
                self.before_start += seq
                _throttled.warning("before_start", f"{topic}: {seq} message(s) from {header.source_id[:64]} "
                                                   "were sent before the recorder listened")
            self._next[stream] = seq + 1
        elif seq == expected:
            self._next[stream] = seq + 1
        elif seq > expected:
            self.gaps += seq - expected
            source = source_name(header.source_id)
            if source not in self.gaps_by_source and len(self.gaps_by_source) >= MAX_GAP_SOURCES:
                source = "other"  # senders' ids come from the wire: keep the counters bounded
            self.gaps_by_source[source] = self.gaps_by_source.get(source, 0) + seq - expected
            _throttled.warning("gap", f"{topic}: gap of {seq - expected} message(s) from "
                                      f"{header.source_id[:64]} before seq {seq}")
            self._next[stream] = seq + 1
        else:
            self.duplicates += 1
            _throttled.warning("duplicate", f"{topic}: duplicate or reordered seq {seq} from "
                                            f"{header.source_id[:64]} (expected {expected})")
        return True


def last_logged_seqs(path: str | Path) -> dict[tuple[str, str, int], int]:
    """Per (topic, source, incarnation): the highest seq in the log's segments at ``path``."""
    last: dict[tuple[str, str, int], int] = {}
    if not segments(path):
        return last
    with LogReader(path) as logged:
        for m in logged.messages():
            if m.msg is not None:
                header = m.msg.header
                stream = (m.topic, header.source_id, header.incarnation)
                last[stream] = max(header.seq, last.get(stream, -1))
    return last


class LogWriter:
    """MCAP file writer keyed by topic: registers schemas and channels as they first appear."""

    def __init__(self, path: str | Path, chunk_size: int = CHUNK_SIZE, reserve: Path | None = None,
                 reserve_bytes: int = DISK_RESERVE_BYTES):
        self.path = Path(path)
        self._file = _DirectFile(self.path, reserve, reserve_bytes)
        self._mcap = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._mcap.start(profile=PROFILE, library=f"pbrl {package_versions()['pbrl']}")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.messages = 0
        self.durable = 0  # messages in chunks already handed to the kernel
        self._chunk_size = chunk_size
        self._open_chunk_bytes = 0
        self._open_chunk_since: float | None = None
        self._finished = False
        self.last_log_time = 0

    def metadata(self, name: str, values: dict[str, str]) -> None:
        self._mcap.add_metadata(name, {k: str(v) for k, v in values.items()})

    def _channel(self, topic: str, cls: type[Message] | None) -> int:
        channel = self._channels.get(topic)
        if channel is None:
            if cls is None:
                encoding, schema, meta = "application/octet-stream", 0, {"pbrl.undecodable": "true"}
            else:
                encoding, meta = "protobuf", {}
                name = cls.DESCRIPTOR.full_name
                schema = self._schemas.get(name)
                if schema is None:
                    data = build_file_descriptor_set(cls).SerializeToString()
                    schema = self._schemas[name] = self._mcap.register_schema(name, "protobuf", data)
                    self._open_chunk_bytes += _RECORD_OVERHEAD + len(name) + len(data) + 16
            channel = self._mcap.register_channel(topic, encoding, schema, meta)
            self._open_chunk_bytes += _RECORD_OVERHEAD + len(topic) + len(encoding) + 64
            self._channels[topic] = channel
        return channel

    def write(self, topic: str, cls: type[Message] | None, payload: bytes, log_time: int,
              publish_time: int, sequence: int) -> None:
        channel = self._channel(topic, cls)
        record_bytes = len(payload) + _RECORD_OVERHEAD + 22  # channel id, sequence, two times
        if self._open_chunk_bytes and self._open_chunk_bytes + record_bytes > self._chunk_size:
            self.flush()  # close the chunk before it would grow past chunk_size
        written_before = self._file.tell()
        self._mcap.add_message(channel, log_time, payload, publish_time, sequence & 0xFFFFFFFF)
        self.messages += 1
        self.last_log_time = log_time
        if self._file.tell() != written_before:  # a message bigger than a chunk: written alone
            self.durable = self.messages
            self._open_chunk_bytes = 0
            self._open_chunk_since = None
        else:
            self._open_chunk_bytes += record_bytes
            if self._open_chunk_since is None:
                self._open_chunk_since = time.monotonic()
        self._check_disk()

    def flush_if_older(self, seconds: float) -> None:
        if self._open_chunk_since is not None and time.monotonic() - self._open_chunk_since >= seconds:
            self.flush()

    def flush(self) -> None:
        self._mcap.flush()
        self.durable = self.messages
        self._open_chunk_bytes = 0
        self._open_chunk_since = None
        self._check_disk()

    def _check_disk(self) -> None:
        if self._file.disk_full:
            raise DiskFull(self._file.disk_full)

    def finish(self) -> None:
        if self._finished:
            return
        self._finished = True
        self._mcap.finish()
        self.durable = self.messages
        self._file.fsync()
        self._file.close()
        self._file.release_reserve()


@dataclass
class RecorderStats:
    received: int = 0
    bytes: int = 0
    undecodable: int = 0
    missed: int = 0  # messages zenoh found missing that no publisher cache held any more

    def as_dict(self, writer: LogWriter, seq: SequenceTracker) -> dict[str, float]:
        out = {
            "received": self.received, "bytes": self.bytes, "undecodable": self.undecodable,
            "written": writer.messages, "durable": writer.durable, "gaps": seq.gaps,
            "duplicates": seq.duplicates, "before_start": seq.before_start,
            "already_logged": seq.already_logged, "missed": self.missed,
        }
        out.update({f"gaps/{source}": n for source, n in seq.gaps_by_source.items()})
        return out


class Recorder:
    def __init__(self, bus: Bus, out: str | Path, run_config: dict | None = None,
                 flush_interval_s: float = 0.5, stats_interval_s: float = 1.0,
                 chunk_size: int = CHUNK_SIZE, capacity: int = 4096,
                 reserve_bytes: int = DISK_RESERVE_BYTES):
        self.bus = bus
        self.topics = bus.topics
        first = first_segment(out)
        for segment, report in recover_segments(first):
            log.warning("recovered the unfinished segment %s: %d messages (reading stopped at: %s); "
                        "its original bytes are in %s.unfinished", segment, report.messages,
                        report.stopped_by, segment.name)
        self.seq = SequenceTracker()
        self.seq.continue_from(last_logged_seqs(first))
        self.segment, path = next_segment(first)
        self.writer = LogWriter(path, chunk_size, first.with_name(first.name + ".reserve"),
                                reserve_bytes)
        self.stats = RecorderStats()
        self.flush_interval_s = flush_interval_s
        self.stats_interval_s = stats_interval_s
        self.failure = ""  # why the recorder stopped before it was asked to
        self._stop = threading.Event()
        self.writer.metadata("pbrl.run", {
            "run_id": bus.run_id, "started_ns": time.time_ns(), "host": socket.gethostname(),
            "recorder": bus.process_id, "segment": self.segment, "incarnation": bus.incarnation,
        })
        self.writer.metadata("pbrl.versions", package_versions())
        if run_config is not None:
            self.writer.metadata("pbrl.config", {"json": json.dumps(run_config, sort_keys=True)})
        # The bus does not deliver the recorder's own messages back to it (loopback=False: a full
        # inbox would block its own publishing); they are written to the log directly.
        self._metrics = bus.publisher(self.topics.metrics(bus.process_id))
        self._status_key = self.topics.status(bus.role, bus.process_id)
        # Subscribe last: everything above is in the file before the first message arrives. The
        # history is every cached publisher's cache, now and when one appears later; recovery
        # asks a publisher's cache for what its heartbeat shows is missing. Its own messages
        # (remote origins only) it writes itself.
        subscriber = zenoh.ext.declare_advanced_subscriber(
            bus.session, self.topics.everything, zenoh.handlers.FifoChannel(capacity),
            allowed_origin=zenoh.Locality.REMOTE,
            history=zenoh.ext.HistoryConfig(detect_late_publishers=True),
            recovery=zenoh.ext.RecoveryConfig(periodic_queries=None, heartbeat=True),
        )
        self._missed = subscriber.sample_miss_listener(zenoh.handlers.FifoChannel(1024))
        self._inbox = Inbox(bus.session, subscriber)
        self.handle(self._status_key, bus.announce(), time.time_ns())  # now others can count on it

    def stop(self) -> None:
        self._stop.set()

    def handle(self, key: str, payload: bytes, log_time: int) -> None:
        self.stats.received += 1
        self.stats.bytes += len(payload)
        try:
            relative = self.topics.relative(key)
        except ValueError:
            relative = key
        cls = schema_for(relative)
        try:
            msg = decode(payload, cls, key) if cls is not None else decode_any(payload, key)
        except MessageError as exc:
            self.stats.undecodable += 1
            _throttled.warning(f"undecodable {topic_kind(key)}", f"{exc}: kept raw on {key}{UNDECODABLE_SUFFIX} "
                                              f"({self.stats.undecodable} so far)")
            self.writer.write(key + UNDECODABLE_SUFFIX, None, payload, log_time, log_time, 0)
            return
        header = msg.header
        if self.seq.observe(key, header):
            # MCAP times are unsigned: a sender's negative stamp is logged with the receive time
            publish_time = header.stamp_ns if header.stamp_ns >= 0 else log_time
            self.writer.write(key, type(msg), payload, log_time, publish_time, header.seq)

    def _count_misses(self) -> None:
        while (miss := self._missed.try_recv()) is not None:
            self.stats.missed += miss.nb
            log.warning("%d message(s) from publisher %s are lost: no cache holds them any more",
                        miss.nb, miss.source)

    def publish_stats(self) -> None:
        self._count_misses()
        metrics = Metrics(role="recorder", step=self.writer.messages)
        metrics.values.update(self.stats.as_dict(self.writer, self.seq))
        self.handle(self._metrics.key, self._metrics.put(metrics), time.time_ns())

    def run(self) -> None:
        next_stats = time.monotonic() + self.stats_interval_s
        try:
            while not self._stop.is_set():
                sample = self._inbox.get(timeout=0.05)
                if sample is not None:
                    self.handle(str(sample.key_expr), sample.payload.to_bytes(), time.time_ns())
                    for sample in self._inbox.drain(256):
                        self.handle(str(sample.key_expr), sample.payload.to_bytes(), time.time_ns())
                self.writer.flush_if_older(self.flush_interval_s)
                if time.monotonic() >= next_stats:
                    self.publish_stats()
                    next_stats = time.monotonic() + self.stats_interval_s
            # what had already arrived is written before the file is closed
            for sample in self._inbox.drain(1 << 30):
                self.handle(str(sample.key_expr), sample.payload.to_bytes(), time.time_ns())
            self.publish_stats()
            self.handle(self._status_key, self.bus.status(ProcessStatus.STOPPING), time.time_ns())
        except BusClosed:
            pass
        except DiskFull as exc:
            self.failure = f"disk full ({exc})"
        finally:
            self._missed.undeclare()
            self._inbox.close()
            self.writer.finish()
            if self.failure:
                self.failure += (f": the log ends at {self.writer.path} with message "
                                 f"{self.writer.messages} of this segment, logged at "
                                 f"{iso_time(self.writer.last_log_time)}")
            log.info("recorder wrote %s", self.stats.as_dict(self.writer, self.seq))


def run_recorder(cfg: BusConfig, run_id: str, out: str, process_id: str = "recorder",
                 run_config: dict | None = None, flush_interval_s: float = 0.5,
                 resumed_from: dict | None = None,
                 reserve_bytes: int = DISK_RESERVE_BYTES) -> int:
    """Record until SIGINT/SIGTERM; returns the exit status (EXIT_STOP_RUN: the disk is full)."""
    with Bus(cfg, run_id, role="recorder", process_id=process_id, announce=False,
             loopback=False) as bus:
        # the handler is in place before the segment file exists: a stop that comes while it is
        # being opened still finishes and indexes it
        stopping = threading.Event()
        recorder = None

        def on_signal(*_) -> None:
            stopping.set()
            if recorder is not None:
                recorder.stop()

        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, on_signal)
        try:
            recorder = Recorder(bus, out, run_config=run_config, flush_interval_s=flush_interval_s,
                                reserve_bytes=reserve_bytes)
        except DiskFull as exc:
            return _stop_run(bus, f"disk full: {exc}")
        if stopping.is_set():
            recorder.stop()
        if resumed_from:
            recorder.writer.metadata("pbrl.resumed_from", {k: str(v) for k, v in resumed_from.items()})
        print(f"recording run {run_id} to {recorder.writer.path} (segment {recorder.segment})",
              flush=True)
        recorder.run()
        if recorder.failure:
            return _stop_run(bus, recorder.failure)
        result = recorder.stats.as_dict(recorder.writer, recorder.seq)
    print(f"recorded {result['written']} messages to {recorder.writer.path} "
          f"(gaps {result['gaps']}, duplicates {result['duplicates']}, "
          f"undecodable {result['undecodable']}, missed {result['missed']})", flush=True)
    return 0


def _stop_run(bus: Bus, reason: str) -> int:
    print(f"recorder stopped: {reason}", flush=True)
    bus.close(ProcessStatus.FAILED, reason)
    return EXIT_STOP_RUN


def main(argv: list[str] | None = None) -> int:
    """``pbrl record``: record every message of a run to its MCAP log until stopped."""
    p = argparse.ArgumentParser(prog="pbrl record", description="Record every message of a run to an MCAP file.")
    add_bus_arguments(p)
    p.add_argument("--run", required=True, help="run id")
    p.add_argument("--out", required=True,
                   help="the run's log, e.g. runs/RUN/log.mcap; a restarted recorder continues it "
                        "in a new segment (log.1.mcap, ...), never truncating one")
    p.add_argument("--id", default="recorder", help="this process's id (default recorder)")
    p.add_argument("--run-config", help="YAML file of the run's config, stored as MCAP metadata")
    p.add_argument("--resumed-from", help="the log of the run this one continues (linked in metadata)")
    p.add_argument("--flush-interval", type=float, default=0.5,
                   help="close an open chunk after this many seconds (default 0.5)")
    p.add_argument("--disk-reserve-mb", type=float, default=8,
                   help="disk space held back to finish the log when the disk fills (default 8)")
    args = p.parse_args(argv)
    run_config = load_yaml(args.run_config) if args.run_config else None
    links = None
    if args.resumed_from:
        with LogReader(args.resumed_from) as old:
            links = {"file": args.resumed_from, "run_id": old.run_id}
    return run_recorder(bus_config_from_args(args), args.run, args.out, process_id=args.id,
                        run_config=run_config, flush_interval_s=args.flush_interval,
                        resumed_from=links, reserve_bytes=int(args.disk_reserve_mb * (1 << 20)))
