"""The recorder: writes every message of a run to one MCAP file.

``pbrl record --run RUN --out FILE`` subscribes to ``pbrl/<RUN>/**`` through a blocking FIFO (a
slow disk pushes back on the publishers instead of losing messages), registers one protobuf
schema per message type and one channel per key, and writes zstd chunks of about 256 KiB.
Finished chunks go straight to the file descriptor, and an open chunk is closed after
``flush_interval_s``, so a killed recorder loses at most the chunk it had open.

A gap or a duplicate in a source's sequence numbers is counted and logged; a payload that does not
decode is still written, raw, on a channel of its own (``<key>#undecodable``), and counted.
"""

from __future__ import annotations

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

from google.protobuf.message import Message
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import build_file_descriptor_set

from pbrl.bus import Bus, BusClosed
from pbrl.config import BusConfig
from pbrl.schema import Header, MessageError, Metrics, ProcessStatus, decode, decode_any
from pbrl.topics import schema_for

log = logging.getLogger(__name__)

CHUNK_SIZE = 256 * 1024
UNDECODABLE_SUFFIX = "#undecodable"  # '#' cannot occur in a zenoh key: no clash with a topic
PROFILE = "pbrl"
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


class _DirectFile:
    """Unbuffered file for mcap's Writer: every record it writes reaches the kernel at once, so a
    SIGKILL cannot lose a finished chunk sitting in a Python buffer."""

    def __init__(self, path: Path):
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self._pos = 0

    def write(self, data) -> int:
        view = memoryview(data)
        while view:
            n = os.write(self._fd, view)
            view = view[n:]
            self._pos += n
        return len(data)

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
    message is not seq 0 began before the recorder listened (``before_start``)."""

    gaps: int = 0          # messages missing between recorded ones
    duplicates: int = 0    # messages seen again or out of order
    before_start: int = 0  # messages sent before the recorder subscribed
    _next: dict = field(default_factory=dict)

    def observe(self, topic: str, header: Header) -> None:
        stream = (topic, header.source_id, header.incarnation)
        seq = header.seq
        expected = self._next.get(stream)
        if expected is None:
            if seq > 0:
                self.before_start += seq
                log.info("%s: %d message(s) from %s were sent before the recorder listened",
                         topic, seq, header.source_id)
            self._next[stream] = seq + 1
        elif seq == expected:
            self._next[stream] = seq + 1
        elif seq > expected:
            self.gaps += seq - expected
            log.warning("%s: gap of %d message(s) from %s before seq %d", topic, seq - expected,
                        header.source_id, seq)
            self._next[stream] = seq + 1
        else:
            self.duplicates += 1
            log.warning("%s: duplicate or reordered seq %d from %s (expected %d)", topic, seq,
                        header.source_id, expected)


class LogWriter:
    """MCAP file writer keyed by topic: registers schemas and channels as they first appear."""

    def __init__(self, path: str | Path, chunk_size: int = CHUNK_SIZE):
        self.path = Path(path)
        self._file = _DirectFile(self.path)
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
        if self._file.tell() != written_before:  # a message bigger than a chunk: written alone
            self.durable = self.messages
            self._open_chunk_bytes = 0
            self._open_chunk_since = None
        else:
            self._open_chunk_bytes += record_bytes
            if self._open_chunk_since is None:
                self._open_chunk_since = time.monotonic()

    def flush_if_older(self, seconds: float) -> None:
        if self._open_chunk_since is not None and time.monotonic() - self._open_chunk_since >= seconds:
            self.flush()

    def flush(self) -> None:
        self._mcap.flush()
        self.durable = self.messages
        self._open_chunk_bytes = 0
        self._open_chunk_since = None

    def finish(self) -> None:
        if self._finished:
            return
        self._finished = True
        self._mcap.finish()
        self.durable = self.messages
        self._file.fsync()
        self._file.close()


@dataclass
class RecorderStats:
    received: int = 0
    bytes: int = 0
    undecodable: int = 0

    def as_dict(self, writer: LogWriter, seq: SequenceTracker) -> dict[str, float]:
        return {
            "received": self.received, "bytes": self.bytes, "undecodable": self.undecodable,
            "written": writer.messages, "durable": writer.durable, "gaps": seq.gaps,
            "duplicates": seq.duplicates, "before_start": seq.before_start,
        }


class Recorder:
    def __init__(self, bus: Bus, out: str | Path, run_config: dict | None = None,
                 flush_interval_s: float = 0.5, stats_interval_s: float = 1.0,
                 chunk_size: int = CHUNK_SIZE, capacity: int = 4096):
        self.bus = bus
        self.topics = bus.topics
        self.writer = LogWriter(out, chunk_size)
        self.seq = SequenceTracker()
        self.stats = RecorderStats()
        self.flush_interval_s = flush_interval_s
        self.stats_interval_s = stats_interval_s
        self._stop = threading.Event()
        self.writer.metadata("pbrl.run", {
            "run_id": bus.run_id, "started_ns": time.time_ns(), "host": socket.gethostname(),
            "recorder": bus.process_id,
        })
        self.writer.metadata("pbrl.versions", package_versions())
        if run_config is not None:
            self.writer.metadata("pbrl.config", {"json": json.dumps(run_config, sort_keys=True)})
        # The bus does not deliver the recorder's own messages back to it (loopback=False: a full
        # inbox would block its own publishing); they are written to the log directly.
        self._metrics = bus.publisher(self.topics.metrics(bus.process_id))
        self._status_key = self.topics.status(bus.role, bus.process_id)
        # Subscribe last: everything above is in the file before the first message arrives.
        self._inbox = bus.inbox(self.topics.everything, capacity=capacity)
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
            log.warning("%s: kept raw on %s%s", exc, key, UNDECODABLE_SUFFIX)
            self.writer.write(key + UNDECODABLE_SUFFIX, None, payload, log_time, log_time, 0)
            return
        header = msg.header
        self.seq.observe(key, header)
        self.writer.write(key, type(msg), payload, log_time, header.stamp_ns, header.seq)

    def publish_stats(self) -> None:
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
        finally:
            self._inbox.close()
            self.writer.finish()
            log.info("recorder wrote %s", self.stats.as_dict(self.writer, self.seq))


def run_recorder(cfg: BusConfig, run_id: str, out: str, process_id: str = "recorder",
                 run_config: dict | None = None, flush_interval_s: float = 0.5,
                 resumed_from: dict | None = None) -> dict:
    with Bus(cfg, run_id, role="recorder", process_id=process_id, announce=False,
             loopback=False) as bus:
        recorder = Recorder(bus, out, run_config=run_config, flush_interval_s=flush_interval_s)
        if resumed_from:
            recorder.writer.metadata("pbrl.resumed_from", {k: str(v) for k, v in resumed_from.items()})
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: recorder.stop())
        print(f"recording run {run_id} to {out}", flush=True)
        recorder.run()
        result = recorder.stats.as_dict(recorder.writer, recorder.seq)
    print(f"recorded {result['written']} messages to {out} "
          f"(gaps {result['gaps']}, duplicates {result['duplicates']}, "
          f"undecodable {result['undecodable']})", flush=True)
    return result
