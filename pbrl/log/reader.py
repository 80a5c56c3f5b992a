"""Reading a run's MCAP log: decoded messages by topic and time, a summary, and recovery.

    with LogReader("runs/RUN") as log:          # a run folder, or a log file
        for m in log.messages(topics=["labels/*"], start_ns=t0, end_ns=t1):
            print(m.topic, m.log_time_ns, m.msg.choice)
        print(format_info(log.summary()))

A run's log is one or more segments: ``log.mcap``, then ``log.1.mcap``, ``log.2.mcap``, ... one
per recorder incarnation (a restarted recorder never writes into an earlier segment). A reader
reads them as one log in log-time order; a message that two segments hold (a publisher's cache
sent it again to a restarted recorder) is read once.

A segment whose writer was killed has no footer and no index; :class:`LogReader` refuses it with a
:class:`LogError` that says to run ``pbrl log recover RUN_DIR``, which rewrites every complete
message into a valid, indexed segment (:func:`recover_segments`), keeping the original bytes as
``<segment>.unfinished``.
"""

from __future__ import annotations

import argparse
import heapq
import io
import json
import os
import re
import signal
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

from pbrl.bus.schema import SCHEMAS, MessageError, decode
from pbrl.bus.topics import ROOT, match

MCAP_MAGIC = b"\x89MCAP0\r\n"
CHUNK_SIZE = 256 * 1024
UNDECODABLE_SUFFIX = "#undecodable"  # '#' cannot occur in a zenoh key: no clash with a topic
RUN_LOG = "log.mcap"                 # a run folder's log (its first segment)
UNFINISHED_SUFFIX = ".unfinished"    # a recovered segment's original bytes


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
    segments: list[str] = field(default_factory=list)
    segment_runs: list[dict[str, str]] = field(default_factory=list)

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


# -- segments


def first_segment(path: str | Path) -> Path:
    """The first segment of the log at ``path``: a run folder's log.mcap, a log file, or the
    first segment of the log that a later segment (``log.2.mcap``) belongs to."""
    path = Path(path)
    if path.is_dir():
        return path / RUN_LOG
    later = re.fullmatch(r"(.+)\.\d+(\.[^.]+)", path.name)
    if later:
        first = path.with_name(later[1] + later[2])
        if first.exists() or _unfinished(first).exists():
            return first
    return path


def segment_path(first: Path, index: int) -> Path:
    """Segment ``index`` of the log whose first segment is ``first``: log.mcap, log.1.mcap, ..."""
    return first if index == 0 else first.with_name(f"{first.stem}.{index}{first.suffix}")


def segment_indices(first: Path) -> list[int]:
    """The indices of the log's segments on disk, finished or not (a segment of which only the
    ``.unfinished`` original is left counts too)."""
    if not first.parent.is_dir():
        return []
    name = re.compile(rf"{re.escape(first.stem)}(?:\.(\d+))?{re.escape(first.suffix)}"
                      rf"(?:{re.escape(UNFINISHED_SUFFIX)})?")
    found = {int(m[1] or 0) for m in map(name.fullmatch, os.listdir(first.parent)) if m}
    return sorted(found)


def segments(path: str | Path) -> list[Path]:
    first = first_segment(path)
    return [segment_path(first, i) for i in segment_indices(first)]


def next_segment(path: str | Path) -> tuple[int, Path]:
    """The index and path of the segment a new recorder of the log at ``path`` writes."""
    first = first_segment(path)
    indices = segment_indices(first)
    index = indices[-1] + 1 if indices else 0
    return index, segment_path(first, index)


def _unfinished(segment: Path) -> Path:
    return segment.with_name(segment.name + UNFINISHED_SUFFIX)


def _recover_command(segment: Path) -> str:
    first = first_segment(segment)
    return f"pbrl log recover {first.parent if first.name == RUN_LOG else first}"


# -- reading


class _Segment:
    """One finished, indexed MCAP file of a log."""

    def __init__(self, path: Path):
        self.path = path
        if not path.exists():
            raise LogError(f"{path} is unfinished: its recovery was interrupted. Run "
                           f"`{_recover_command(path)}` to finish it")
        self.file = open(path, "rb")
        try:
            if self.file.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
                raise LogError(f"{path} is not an MCAP file")
            if not is_finished(path):
                raise LogError(
                    f"{path} is unfinished (its writer was killed before writing the index). "
                    f"Run `{_recover_command(path)}` to rescue every complete message (the "
                    f"original bytes are kept as {_unfinished(path).name})"
                )
            self.file.seek(0)
            self.reader = SeekingReader(self.file)
            try:
                self.summary = self.reader.get_summary()
            except McapError as exc:
                raise LogError(f"{path}: damaged index ({exc}); try `pbrl log recover`") from None
            if self.summary is None:
                raise LogError(f"{path} has no summary section; run `pbrl log recover`")
            self.metadata = {m.name: dict(m.metadata) for m in self.reader.iter_metadata()}
        except BaseException:
            self.file.close()
            raise


class LogReader:
    """A run's log, all its segments read as one: ``path`` is the run folder or any segment."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        paths = segments(self.path)
        if not paths:
            raise LogError(f"{self.path}: no such file" if not self.path.is_dir()
                           else f"{self.path}: no {RUN_LOG} in this folder")
        self._segments: list[_Segment] = []
        try:
            for segment in paths:
                self._segments.append(_Segment(segment))
        except BaseException:
            self.close()
            raise

    @property
    def segments(self) -> list[Path]:
        return [s.path for s in self._segments]

    def close(self) -> None:
        for segment in self._segments:
            segment.file.close()

    def __enter__(self) -> "LogReader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def run_id(self) -> str:
        for segment in self._segments:
            run = segment.metadata.get("pbrl.run", {}).get("run_id")
            if run:
                return run
        for topic in self.topics():
            parts = topic.split("/")
            if len(parts) > 2 and parts[0] == ROOT:
                return parts[1]
        return ""

    def topics(self) -> list[str]:
        return sorted({c.topic for s in self._segments for c in s.summary.channels.values()})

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
        """Messages in log-time order, on the given topics, with start_ns <= log time < end_ns.

        A message two segments hold is yielded once, from the earlier one. The recorder writes a
        message's header stamp and seq as the record's publish time and sequence, so
        (topic, publish time, sequence) names a message: the same source, incarnation and seq."""
        wanted = self._resolve(topics)
        if wanted is not None and not wanted:
            return
        streams = [
            segment.reader.iter_messages(topics=wanted, starting_at=start_ns,
                                         ending_before=end_ns, log_time_order=True)
            for segment in self._segments
        ]
        merged = heapq.merge(*streams, key=lambda item: item[2].log_time)
        seen: set[tuple[str, int, int]] | None = set() if len(streams) > 1 else None
        for schema, channel, record in merged:
            if seen is not None and schema is not None:
                key = (channel.topic, record.publish_time, record.sequence)
                if key in seen:
                    continue
                seen.add(key)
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

    def summary(self) -> LogSummary:
        """The segments' statistics added up (``message_count``: messages stored, a message two
        segments hold counted twice), their topics, and the metadata of the first segment that has
        each record; ``segment_runs`` holds every segment's ``pbrl.run`` record."""
        topics: dict[str, TopicInfo] = {}
        metadata: dict[str, dict[str, str]] = {}
        message_count = chunk_count = 0
        starts, ends = [], []
        for segment in self._segments:
            s = segment.summary
            stats = s.statistics
            counts = stats.channel_message_counts if stats else {}
            for cid, channel in s.channels.items():
                schema = s.schemas.get(channel.schema_id)
                info = topics.setdefault(
                    channel.topic, TopicInfo(channel.topic, schema.name if schema else "", 0)
                )
                info.count += counts.get(cid, 0)
            if stats and stats.message_count:
                message_count += stats.message_count
                starts.append(stats.message_start_time)
                ends.append(stats.message_end_time)
            chunk_count += stats.chunk_count if stats else len(s.chunk_indexes)
            for name, values in segment.metadata.items():
                metadata.setdefault(name, values)
        return LogSummary(
            path=str(self.path),
            size_bytes=sum(os.path.getsize(s.path) for s in self._segments),
            run_id=self.run_id,
            message_count=message_count,
            start_ns=min(starts, default=0),
            end_ns=max(ends, default=0),
            chunk_count=chunk_count,
            topics=sorted(topics.values(), key=lambda t: t.topic),
            metadata=metadata,
            segments=[str(s.path) for s in self._segments],
            segment_runs=[s.metadata.get("pbrl.run", {}) for s in self._segments],
        )


def iso_time(ns: int) -> str:
    return datetime.fromtimestamp(ns / 1e9, timezone.utc).isoformat(timespec="milliseconds")


def format_info(s: LogSummary) -> str:
    lines = [
        f"file:      {s.path} ({s.size_bytes / 1e6:.2f} MB, {s.chunk_count} chunks)",
        *(f"segment:   {path}" for path in s.segments if len(s.segments) > 1),
        f"run:       {s.run_id}",
        f"messages:  {s.message_count}",
    ]
    if s.message_count:
        lines.append(
            f"time span: {iso_time(s.start_ns)} .. {iso_time(s.end_ns)} "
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
        head = f_in.read(len(MCAP_MAGIC))
        if head != MCAP_MAGIC and not MCAP_MAGIC.startswith(head):  # killed within the magic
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


def recover_segments(path: str | Path) -> list[tuple[Path, RecoverReport]]:
    """Make every unfinished segment of the log at ``path`` (a run folder or a segment) readable:
    its complete messages are rewritten into a valid segment of the same name, and the original
    bytes are kept beside it as ``<segment>.unfinished``. Returns what each recovery found."""
    done = []
    for segment in segments(path):
        original = _unfinished(segment)
        if not segment.exists():  # an earlier recovery stopped before renaming its result
            source = original
        elif is_finished(segment):
            continue
        elif original.exists():
            raise LogError(f"{segment} is unfinished and {original} exists too: keep the one to "
                           "recover and move the other away")
        else:
            source = segment
        rewritten = segment.with_name(segment.name + ".recovering")
        report = recover(source, rewritten)
        if source == segment:
            os.rename(segment, original)
        os.rename(rewritten, segment)
        done.append((segment, report))
    return done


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


def _end_quietly_on_closed_pipe() -> None:
    # `pbrl log info f | head` ends quietly. Only the log commands: a process with a zenoh session
    # must keep Python's SIG_IGN, or a peer that resets a TCP connection kills it without a word.
    signal.signal(signal.SIGPIPE, signal.SIG_DFL)


def info_main(argv: list[str] | None = None) -> int:
    """``pbrl log info FILE``."""
    _end_quietly_on_closed_pipe()
    p = argparse.ArgumentParser(prog="pbrl log info", description="Topics, message counts, time span, config.")
    p.add_argument("file", help="a run folder or a log file (all its segments are read)")
    args = p.parse_args(argv)
    with LogReader(args.file) as log:
        print(format_info(log.summary()))
    return 0


def recover_main(argv: list[str] | None = None) -> int:
    """``pbrl log recover FILE [-o OUT]``."""
    _end_quietly_on_closed_pipe()
    p = argparse.ArgumentParser(prog="pbrl log recover",
                                description="Rewrite a killed recorder's file as a valid indexed one.")
    p.add_argument("file", help="a run folder or a log: its unfinished segments are rewritten in "
                                "place, the original bytes kept as <segment>.unfinished")
    p.add_argument("-o", "--out", help="write the recovered copy of one FILE here instead")
    args = p.parse_args(argv)
    if args.out:
        done = [(args.out, recover(args.file, args.out))]
    else:
        done = recover_segments(args.file)
        if not done:
            print(f"{args.file}: every segment is finished; nothing to recover")
    for out, report in done:
        print(
            f"recovered {report.messages} messages in {report.chunks} chunks "
            f"and {report.metadata} metadata records into {out}; reading stopped at: "
            f"{report.stopped_by}" + ("" if args.out else f" (original bytes: {out}.unfinished)")
        )
    return 0
