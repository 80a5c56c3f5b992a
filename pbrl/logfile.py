"""Reading a run's MCAP log: decoded messages by topic and time, a summary, and recovery.

    with LogReader("run.mcap") as log:
        for m in log.messages(topics=["labels/*"], start_ns=t0, end_ns=t1):
            print(m.topic, m.log_time_ns, m.msg.choice)
        print(format_info(log.summary()))

A file whose writer was killed has no footer and no index; :class:`LogReader` refuses it with a
:class:`LogError` that says to run ``pbrl log recover``, which rewrites every complete message
into a valid, indexed file (:func:`recover`).
"""

from __future__ import annotations

import io
import json
import os
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Iterable, Iterator

from google.protobuf.message import Message
from mcap.exceptions import McapError
from mcap.reader import SeekingReader
from mcap.records import Attachment, Channel, Chunk, Footer, Metadata, Schema
from mcap.records import Message as McapMessage
from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from pbrl.recorder import CHUNK_SIZE, UNDECODABLE_SUFFIX
from pbrl.schema import SCHEMAS, MessageError, decode
from pbrl.topics import ROOT, match

MCAP_MAGIC = b"\x89MCAP0\r\n"


class LogError(RuntimeError):
    """A log file that cannot be read as asked; the text says what to do."""


@dataclass
class LoggedMessage:
    topic: str            # the full key, e.g. pbrl/run-1/traj/actor-0
    log_time_ns: int      # when the recorder received it
    publish_time_ns: int  # the sender's header stamp
    schema: str           # protobuf message name, "" for undecodable payloads
    data: bytes           # the bytes that were on the wire
    msg: Message | None   # decoded message (None for undecodable payloads, or decode=False)


@dataclass
class TopicInfo:
    topic: str
    schema: str
    count: int


@dataclass
class LogSummary:
    path: str
    size_bytes: int
    run_id: str
    message_count: int
    start_ns: int
    end_ns: int
    chunk_count: int
    topics: list[TopicInfo]
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)

    @property
    def config(self) -> dict | None:
        text = self.metadata.get("pbrl.config", {}).get("json")
        return json.loads(text) if text else None


def is_finished(path: str | Path) -> bool:
    """Whether the file ends with the MCAP magic (its writer wrote the footer)."""
    with open(path, "rb") as f:
        f.seek(0, io.SEEK_END)
        if f.tell() < 2 * len(MCAP_MAGIC):
            return False
        f.seek(-len(MCAP_MAGIC), io.SEEK_END)
        return f.read() == MCAP_MAGIC


class LogReader:
    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.exists():
            raise LogError(f"{self.path}: no such file")
        self._file = open(self.path, "rb")
        try:
            if self._file.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
                raise LogError(f"{self.path} is not an MCAP file")
            if not is_finished(self.path):
                raise LogError(
                    f"{self.path} is unfinished (its writer was killed before writing the index). "
                    f"Run `pbrl log recover {self.path} -o FIXED.mcap` to rescue every complete "
                    "message, then read FIXED.mcap"
                )
            self._file.seek(0)
            self._reader = SeekingReader(self._file)
            try:
                self._summary = self._reader.get_summary()
            except McapError as exc:
                raise LogError(f"{self.path}: damaged index ({exc}); try `pbrl log recover`") from None
            if self._summary is None:
                raise LogError(f"{self.path} has no summary section; run `pbrl log recover`")
        except BaseException:
            self._file.close()
            raise

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> "LogReader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def run_id(self) -> str:
        run = self._metadata().get("pbrl.run", {}).get("run_id")
        if run:
            return run
        for channel in self._summary.channels.values():
            parts = channel.topic.split("/")
            if len(parts) > 2 and parts[0] == ROOT:
                return parts[1]
        return ""

    def topics(self) -> list[str]:
        return sorted({c.topic for c in self._summary.channels.values()})

    def _resolve(self, patterns: Iterable[str] | str | None) -> list[str] | None:
        """Topic patterns, absolute or relative to the run (``traj/*``), -> channel topics.
        Undecodable payloads are selected only by patterns ending in ``#undecodable``."""
        if patterns is None:
            return None
        if isinstance(patterns, str):
            patterns = [patterns]
        prefix = f"{ROOT}/{self.run_id}/"
        wanted = []
        for topic in self.topics():
            relative = topic[len(prefix):] if topic.startswith(prefix) else topic
            for pattern in patterns:
                if topic.endswith(UNDECODABLE_SUFFIX) != pattern.endswith(UNDECODABLE_SUFFIX):
                    continue  # raw undecodable channels are selected only by asking for them
                if topic == pattern or match(pattern, relative) or match(pattern, topic):
                    wanted.append(topic)
                    break
        return wanted

    def messages(
        self, topics: Iterable[str] | str | None = None, start_ns: int | None = None,
        end_ns: int | None = None, decode_messages: bool = True,
    ) -> Iterator[LoggedMessage]:
        """Messages in log-time order, on the given topics, with start_ns <= log time < end_ns."""
        wanted = self._resolve(topics)
        if wanted is not None and not wanted:
            return
        for schema, channel, record in self._reader.iter_messages(
            topics=wanted, starting_at=start_ns, ending_before=end_ns, log_time_order=True
        ):
            yield self._logged(schema, channel, record, decode_messages)

    def _logged(self, schema: Schema | None, channel: Channel, record: McapMessage,
                decode_messages: bool) -> LoggedMessage:
        name = schema.name if schema is not None else ""
        msg = None
        if decode_messages and name in SCHEMAS:
            try:
                msg = decode(record.data, SCHEMAS[name][0], channel.topic)
            except MessageError as exc:
                raise LogError(f"{self.path}: {exc}") from None
        return LoggedMessage(
            channel.topic, record.log_time, record.publish_time, name, record.data, msg
        )

    def _metadata(self) -> dict[str, dict[str, str]]:
        return {m.name: dict(m.metadata) for m in self._reader.iter_metadata()}

    def summary(self) -> LogSummary:
        s = self._summary
        stats = s.statistics
        counts = stats.channel_message_counts if stats else {}
        topics: dict[str, TopicInfo] = {}
        for cid, channel in s.channels.items():
            schema = s.schemas.get(channel.schema_id)
            info = topics.setdefault(
                channel.topic, TopicInfo(channel.topic, schema.name if schema else "", 0)
            )
            info.count += counts.get(cid, 0)
        return LogSummary(
            path=str(self.path),
            size_bytes=os.path.getsize(self.path),
            run_id=self.run_id,
            message_count=stats.message_count if stats else 0,
            start_ns=stats.message_start_time if stats else 0,
            end_ns=stats.message_end_time if stats else 0,
            chunk_count=stats.chunk_count if stats else len(s.chunk_indexes),
            topics=sorted(topics.values(), key=lambda t: t.topic),
            metadata=self._metadata(),
        )


def _stamp(ns: int) -> str:
    return datetime.fromtimestamp(ns / 1e9, timezone.utc).isoformat(timespec="milliseconds")


def format_info(s: LogSummary) -> str:
    lines = [
        f"file:      {s.path} ({s.size_bytes / 1e6:.2f} MB, {s.chunk_count} chunks)",
        f"run:       {s.run_id}",
        f"messages:  {s.message_count}",
    ]
    if s.message_count:
        lines.append(
            f"time span: {_stamp(s.start_ns)} .. {_stamp(s.end_ns)} "
            f"({(s.end_ns - s.start_ns) / 1e9:.3f} s)"
        )
    lines.append("topics:")
    width = max((len(t.topic) for t in s.topics), default=10)
    for t in s.topics:
        kind = t.schema or ("raw, undecodable" if t.topic.endswith(UNDECODABLE_SUFFIX) else "raw")
        lines.append(f"  {t.topic:<{width}}  {t.count:>9}  {kind}")
    for name, values in sorted(s.metadata.items()):
        if name == "pbrl.config":
            lines.append("config:")
            cfg = s.config or {}
            lines.extend("  " + line for line in json.dumps(cfg, indent=2, sort_keys=True).splitlines())
        else:
            lines.append(f"{name}:")
            lines.extend(f"  {k}: {v}" for k, v in sorted(values.items()))
    return "\n".join(lines)


@dataclass
class RecoverReport:
    messages: int
    chunks: int
    metadata: int
    stopped_by: str  # why reading stopped: "end of file" or the damage found


def recover(src: str | Path, dst: str | Path) -> RecoverReport:
    """Copy every complete record of a (possibly truncated) MCAP file into a valid indexed one.

    Reading stops at the first incomplete or damaged record; messages of the chunk being written
    when the writer died are lost, everything before it is kept with its original times.
    """
    src, dst = Path(src), Path(dst)
    if src.resolve() == dst.resolve():
        raise LogError("recover writes a new file: give an output path other than the input")
    messages = chunks = metadata = 0
    stopped_by = "end of file"
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    with open(src, "rb") as f_in, open(dst, "wb") as f_out:
        if f_in.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise LogError(f"{src} is not an MCAP file")
        f_in.seek(0)
        writer = Writer(f_out, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
        reader = StreamReader(f_in, emit_chunks=True, validate_crcs=True)
        started = False
        try:
            for record in reader.records:
                if not started:
                    profile = getattr(record, "profile", "")
                    writer.start(profile=profile, library="pbrl log recover")
                    started = True
                if isinstance(record, Chunk):
                    try:
                        inner = breakup_chunk(record, validate_crc=True)
                    except (CRCValidationError, McapError, ValueError) as exc:
                        stopped_by = f"damaged chunk ({exc})"
                        break
                    chunks += 1
                    for r in inner:
                        messages += _copy(writer, r, schema_ids, channel_ids)
                elif isinstance(record, Footer):
                    break
                else:
                    if isinstance(record, Metadata):
                        metadata += 1
                    messages += _copy(writer, record, schema_ids, channel_ids)
        except (McapError, EOFError, ValueError, OSError) as exc:
            stopped_by = f"truncated record ({type(exc).__name__}: {exc})"
        if not started:
            writer.start(profile="", library="pbrl log recover")
        writer.finish()
    return RecoverReport(messages, chunks, metadata, stopped_by)


def _copy(writer: Writer, record, schema_ids, channel_ids) -> int:
    """Re-emit one record with new ids; returns 1 for a message."""
    if isinstance(record, Schema):
        if record.id not in schema_ids:
            schema_ids[record.id] = writer.register_schema(record.name, record.encoding, record.data)
    elif isinstance(record, Channel):
        if record.id not in channel_ids:
            schema = schema_ids.get(record.schema_id, 0) if record.schema_id else 0
            channel_ids[record.id] = writer.register_channel(
                record.topic, record.message_encoding, schema, dict(record.metadata)
            )
    elif isinstance(record, McapMessage):
        channel = channel_ids.get(record.channel_id)
        if channel is None:
            return 0
        writer.add_message(channel, record.log_time, record.data, record.publish_time, record.sequence)
        return 1
    elif isinstance(record, Metadata):
        writer.add_metadata(record.name, dict(record.metadata))
    elif isinstance(record, Attachment):
        writer.add_attachment(record.create_time, record.log_time, record.name, record.media_type, record.data)
    return 0
