"""A run's log as segments: naming, no truncation, merged reading, unfinished segments."""

from __future__ import annotations

import subprocess
import sys

import pytest

from pbrl.bus import schema as S
from pbrl.log.reader import LogError, LogReader, next_segment, recover_segments, segments
from pbrl.log.recorder import LogWriter

RUN = "seg-run"


def label(seq: int, source: str = "labeler-oracle", incarnation: int = 7) -> S.Label:
    msg = S.Label(query_id=f"q-{seq:06d}", labeler_id=source, choice=S.Choice.LEFT)
    S.stamp(msg.header, RUN, source, seq, incarnation)
    return msg


def write_segment(path, messages, finish: bool = True) -> LogWriter:
    """``messages``: (log time, message) pairs, written on labels/<source>."""
    index = next_segment(path)[0]
    writer = LogWriter(path, reserve=None)
    writer.metadata("pbrl.run", {"run_id": RUN, "segment": str(index)})
    for log_time, msg in messages:
        writer.write(f"pbrl/{RUN}/labels/{msg.header.source_id}", S.Label, S.encode(msg), log_time,
                     msg.header.stamp_ns, msg.header.seq)
    if finish:
        writer.finish()
    else:
        writer.flush()  # the chunks reach the file, the footer and index never do
    return writer


def test_segment_names_follow_the_existing_segments(tmp_path):
    first = tmp_path / "log.mcap"
    assert next_segment(tmp_path) == (0, first)
    first.write_bytes(b"x")
    assert next_segment(first) == (1, tmp_path / "log.1.mcap")
    (tmp_path / "log.1.mcap.unfinished").write_bytes(b"x")   # a segment whose recovery stopped
    (tmp_path / "log.mcap.reserve").write_bytes(b"x")        # not a segment
    (tmp_path / "other.mcap").write_bytes(b"x")              # another log
    assert next_segment(tmp_path) == (2, tmp_path / "log.2.mcap")
    assert segments(tmp_path / "log.1.mcap") == [first, tmp_path / "log.1.mcap"]
    assert segments(tmp_path / "other.mcap") == [tmp_path / "other.mcap"]


def test_a_writer_never_truncates_an_existing_file(tmp_path):
    path = tmp_path / "log.mcap"
    write_segment(path, [(1, label(0))])
    before = path.read_bytes()
    with pytest.raises(FileExistsError):
        LogWriter(path)
    assert path.read_bytes() == before


def test_segments_are_read_as_one_log_in_log_time_order_each_message_once(tmp_path):
    msgs = [label(i) for i in range(6)]
    other = label(0, source="labeler-mistake")
    write_segment(tmp_path / "log.mcap", [(10, msgs[0]), (20, msgs[1]), (30, msgs[2]), (35, other)])
    # the restarted recorder got msgs[2] again from the publisher's cache, then the rest
    write_segment(tmp_path / "log.1.mcap", [(40, msgs[2]), (41, msgs[3]), (42, msgs[4])])
    write_segment(tmp_path / "log.2.mcap", [(50, msgs[5])])

    for path in (tmp_path, tmp_path / "log.mcap", tmp_path / "log.2.mcap"):
        with LogReader(path) as log:
            got = [(m.log_time_ns, m.msg.header.source_id, m.msg.header.seq) for m in log.messages("labels/*")]
            summary = log.summary()
        assert got == [(10, "labeler-oracle", 0), (20, "labeler-oracle", 1), (30, "labeler-oracle", 2),
                       (35, "labeler-mistake", 0), (41, "labeler-oracle", 3), (42, "labeler-oracle", 4),
                       (50, "labeler-oracle", 5)]
    assert summary.run_id == RUN
    assert (summary.start_ns, summary.end_ns, summary.message_count) == (10, 50, 8)   # stored
    assert [r["segment"] for r in summary.segment_runs] == ["0", "1", "2"]
    assert {t.topic: t.count for t in summary.topics}[f"pbrl/{RUN}/labels/labeler-oracle"] == 7
    with LogReader(tmp_path) as log:   # a time window over segments
        assert [m.log_time_ns for m in log.messages(start_ns=30, end_ns=42)] == [30, 35, 41]
    info = subprocess.run([sys.executable, "-m", "pbrl.cli", "log", "info", str(tmp_path)],
                          capture_output=True, text=True)
    assert info.returncode == 0 and "log.2.mcap" in info.stdout, info.stderr


def test_an_unfinished_segment_is_named_and_recovered_in_place_keeping_its_bytes(tmp_path):
    write_segment(tmp_path / "log.mcap", [(10, label(0)), (20, label(1))])
    write_segment(tmp_path / "log.1.mcap", [(30, label(2)), (40, label(3))], finish=False)
    write_segment(tmp_path / "log.2.mcap", [(50, label(4))])
    killed = (tmp_path / "log.1.mcap").read_bytes()

    with pytest.raises(LogError, match=rf"log\.1\.mcap is unfinished.*pbrl log recover {tmp_path}`"):
        LogReader(tmp_path)
    info = subprocess.run([sys.executable, "-m", "pbrl.cli", "log", "info", str(tmp_path)],
                          capture_output=True, text=True)
    assert info.returncode == 2 and f"pbrl log recover {tmp_path}" in info.stderr, info.stderr

    fixed = subprocess.run([sys.executable, "-m", "pbrl.cli", "log", "recover", str(tmp_path)],
                           capture_output=True, text=True)
    assert fixed.returncode == 0 and "recovered 2 messages" in fixed.stdout, fixed.stdout + fixed.stderr
    assert (tmp_path / "log.1.mcap.unfinished").read_bytes() == killed
    with LogReader(tmp_path) as log:
        assert [m.msg.header.seq for m in log.messages("labels/*")] == [0, 1, 2, 3, 4]
    assert recover_segments(tmp_path) == []   # nothing left to do
