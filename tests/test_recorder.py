"""The recorder as a real process: zero loss, sequence checks, bad input, SIGKILL and recovery."""

from __future__ import annotations

import collections
import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from pbrl.bus import schema as S
from pbrl.bus.session import Bus
from pbrl.config import BusConfig
from pbrl.log.reader import LogError, LogReader
from pbrl.log.recorder import UNDECODABLE_SUFFIX

from messages import examples

RECORDER_TOKEN_TIMEOUT = 20


def start_recorder(procs, router, run_id, out, *extra):
    return procs.pbrl("record", "--run", run_id, "--out", str(out), "--connect", router, *extra,
                      name="recorder")


def wait_member(bus: Bus, role: str, timeout: float = RECORDER_TOKEN_TIMEOUT):
    deadline = time.monotonic() + timeout
    while not bus.members(role):
        assert time.monotonic() < deadline, f"no {role} came up"
        time.sleep(0.05)


def wait_stats(stats_sub, predicate, timeout: float, proc=None, procs=None) -> dict:
    """Latest recorder metrics once ``predicate(values)`` holds."""
    deadline = time.monotonic() + timeout
    values: dict = {}
    while time.monotonic() < deadline:
        got = stats_sub.get(timeout=0.5)
        if got is not None:
            values = dict(got.msg.values)
            if predicate(values):
                return values
    detail = procs.output(proc) if proc is not None else ""
    raise AssertionError(f"recorder stats never satisfied the test: {values}\n{detail[-2000:]}")


def per_source_seqs(path, pattern="traj/*"):
    seqs = collections.defaultdict(list)
    with LogReader(path) as log:
        for m in log.messages(topics=[pattern]):
            seqs[m.msg.header.source_id].append(m.msg.header.seq)
    return seqs


@pytest.mark.timeout(180)
def test_records_10000_messages_from_3_processes_with_zero_loss(procs, router, run_id, tmp_path):
    out = tmp_path / "run.mcap"
    run_config = tmp_path / "run.yaml"
    run_config.write_text("env: HalfCheetah-v5\nseed: 3\n")
    recorder = start_recorder(procs, router, run_id, out, "--run-config", str(run_config))
    counts = {"pub-0": 3334, "pub-1": 3333, "pub-2": 3333}
    with Bus(BusConfig(connect=[router]), run_id, role="tester", process_id="tester") as bus:
        stats = bus.subscribe(bus.topics.metrics("recorder"), S.Metrics)
        wait_member(bus, "recorder")
        pubs = [procs.start("-m", "pbrl.bus.loadgen", "--run", run_id, "--id", pid, "--count", str(n),
                            "--steps", "20", "--connect", router, name=pid)
                for pid, n in counts.items()]
        for p in pubs:
            assert procs.wait(p, 120) == 0, procs.output(p)
        wait_stats(stats, lambda v: v.get("received", 0) >= 10000 + 3, 60, recorder, procs)
    procs.stop(recorder, signal.SIGINT)
    assert recorder.returncode == 0, procs.output(recorder)
    assert "gaps 0, duplicates 0, undecodable 0" in procs.output(recorder)

    seqs = per_source_seqs(out)
    assert {k: len(v) for k, v in seqs.items()} == counts
    for source, got in seqs.items():
        assert sorted(got) == list(range(counts[source])), f"{source}: sequence broken"

    with LogReader(out) as log:
        summary = log.summary()
        assert summary.run_id == run_id
        assert summary.config == {"env": "HalfCheetah-v5", "seed": 3}
        assert summary.metadata["pbrl.versions"]["torch"].startswith("2.13.0")
        assert {t.topic: t.count for t in summary.topics}[f"pbrl/{run_id}/traj/pub-1"] == 3333
        # time-range selection: the second half of the log by log time
        mid = (summary.start_ns + summary.end_ns) // 2
        later = list(log.messages(topics="traj/pub-0", start_ns=mid, decode_messages=False))
        earlier = list(log.messages(topics="traj/pub-0", end_ns=mid, decode_messages=False))
        assert len(later) + len(earlier) == 3334
        assert all(m.log_time_ns >= mid for m in later) and all(m.log_time_ns < mid for m in earlier)
    # MCAP chunks stay within 256 KiB
    from mcap.reader import make_reader
    with open(out, "rb") as f:
        chunk_sizes = [c.uncompressed_size for c in make_reader(f).get_summary().chunk_indexes]
    assert max(chunk_sizes) <= 256 * 1024


@pytest.mark.timeout(180)
def test_sigkill_then_recover_keeps_everything_but_the_open_chunk(procs, router, run_id, tmp_path):
    out = tmp_path / "killed.mcap"
    recorder = start_recorder(procs, router, run_id, out)
    with Bus(BusConfig(connect=[router]), run_id, role="tester", process_id="tester") as bus:
        stats = bus.subscribe(bus.topics.metrics("recorder"), S.Metrics)
        wait_member(bus, "recorder")
        pubs = [procs.start("-m", "pbrl.bus.loadgen", "--run", run_id, "--id", f"pub-{i}", "--count",
                            "100000", "--steps", "20", "--rate", "300", "--connect", router,
                            name=f"pub-{i}") for i in range(2)]
        last = wait_stats(stats, lambda v: v.get("durable", 0) >= 600, 60, recorder, procs)
        procs.stop(recorder, signal.SIGKILL)
        for p in pubs:
            procs.stop(p)

    info = subprocess.run([sys.executable, "-m", "pbrl.cli", "log", "info", str(out)],
                          capture_output=True, text=True)
    assert info.returncode == 2 and "pbrl log recover" in info.stderr, info.stderr
    with pytest.raises(LogError, match="unfinished"):
        LogReader(out)

    fixed = tmp_path / "fixed.mcap"
    rec = subprocess.run([sys.executable, "-m", "pbrl.cli", "log", "recover", str(out), "-o", str(fixed)],
                         capture_output=True, text=True)
    assert rec.returncode == 0, rec.stderr
    info = subprocess.run([sys.executable, "-m", "pbrl.cli", "log", "info", str(fixed)],
                          capture_output=True, text=True)
    assert info.returncode == 0, info.stderr
    assert f"pbrl/{run_id}/traj/pub-0" in info.stdout and "pbrl.versions" in info.stdout

    seqs = per_source_seqs(fixed)
    with LogReader(fixed) as log:
        recovered = log.summary().message_count
    # everything that was in finished chunks when the recorder last reported is there ...
    assert recovered >= last["durable"] > 0
    # ... and of what it had received then, at most one open chunk (256 KiB of ~5.8 KB messages)
    assert last["received"] - recovered <= 256 * 1024 // 5700 + 1
    # nothing is missing in the middle: each source's recovered messages are a prefix
    for source, got in seqs.items():
        assert got == list(range(len(got))), f"{source}: hole in recovered sequence"


@pytest.mark.timeout(120)
def test_bad_payloads_are_kept_counted_and_do_not_stop_the_recorder(procs, router, run_id, tmp_path):
    out = tmp_path / "bad.mcap"
    recorder = start_recorder(procs, router, run_id, out)
    label = examples()["labels/oracle-0"]
    with Bus(BusConfig(connect=[router]), run_id, role="tester", process_id="tester") as bus:
        stats = bus.subscribe(bus.topics.metrics("recorder"), S.Metrics)
        wait_member(bus, "recorder")
        labels = bus.publisher(bus.topics.labels("oracle-0"))
        chunks = bus.publisher(bus.topics.traj("actor-0"))

        garbage = b"\x07not a protobuf at all"
        truncated = S.encode(examples()["traj/actor-0"])[:-100]
        newer = S.decode(S.encode(label), S.Label)
        newer.header.schema_major = 9
        newer = newer.SerializeToString()
        labels.put(label)                                 # seq 0
        chunks.put_raw(garbage)
        chunks.put_raw(truncated)
        labels.put_raw(newer)
        labels.put(label)                                 # seq 1
        labels.seq = 3
        labels.put(label)                                 # seq 3: gap of one
        labels.seq = 3
        labels.put(label)                                 # seq 3 again: duplicate
        values = wait_stats(stats, lambda v: v.get("undecodable", 0) >= 3 and v.get("duplicates", 0) >= 1,
                            30, recorder, procs)
        assert recorder.poll() is None, "recorder died on bad input"
        assert (values["undecodable"], values["gaps"], values["duplicates"]) == (3, 1, 1)
        # and it keeps recording valid messages afterwards
        labels.put(label)
        wait_stats(stats, lambda v: v.get("written", 0) >= 8, 30, recorder, procs)
    procs.stop(recorder, signal.SIGINT)
    log_text = procs.output(recorder)
    assert "not end with the pbrl end marker" in log_text and "newer than this reader" in log_text

    with LogReader(out) as log:
        raw = {t: [m.data for m in log.messages(topics=[t], decode_messages=False)] for t in log.topics()}
        good = [m.msg.header.seq for m in log.messages(topics="labels/*")]
    # a generic protobuf decoder reads the log from the schemas registered in it, as Foxglove does
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory
    with open(out, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        generic = [m.decoded_message for m in reader.iter_decoded_messages(topics=[f"pbrl/{run_id}/labels/oracle-0"])]
    assert [(g.query_id, g.choice) for g in generic] == [("q-000042", S.Choice.RIGHT)] * 5
    assert sorted(raw[f"pbrl/{run_id}/traj/actor-0{UNDECODABLE_SUFFIX}"]) == sorted([garbage, truncated])
    assert raw[f"pbrl/{run_id}/labels/oracle-0{UNDECODABLE_SUFFIX}"] == [newer]
    assert good == [0, 1, 3, 3, 4]


def logged_keys(path) -> set[tuple[str, int]]:
    with LogReader(path) as log:
        return {(m.msg.header.source_id, m.msg.header.seq) for m in log.messages(topics=["traj/*"])}


@pytest.mark.timeout(180)
def test_restarted_recorder_continues_in_a_new_segment_and_fetches_what_it_missed(
        procs, router, run_id, tmp_path):
    from pbrl.log.reader import recover

    run_dir = tmp_path / "run"
    run_dir.mkdir()
    out = run_dir / "log.mcap"
    recorder = start_recorder(procs, router, run_id, out)
    # 30 s at 10 a second: the publishers outlive the restart, and their caches (CACHE_CHUNKS, 128)
    # hold 12.8 s, room for the 3 s outage and a restarted recorder's start on a loaded machine (at
    # 20 a second, 6.4 s, a CI run once lost 71 messages to a slow start)
    count = 300
    with Bus(BusConfig(connect=[router]), run_id, role="tester", process_id="tester") as bus:
        stats = bus.subscribe(bus.topics.metrics("recorder"), S.Metrics)
        wait_member(bus, "recorder")
        pubs = [procs.start("-m", "pbrl.bus.loadgen", "--run", run_id, "--id", f"pub-{i}", "--count",
                            str(count), "--steps", "20", "--rate", "10", "--connect", router,
                            name=f"pub-{i}") for i in range(2)]
        wait_stats(stats, lambda v: v.get("durable", 0) >= 100, 60, recorder, procs)
        procs.stop(recorder, signal.SIGKILL)
        killed = out.read_bytes()
        recover(out, tmp_path / "first-recorder.mcap")   # what the first recorder had made durable
        time.sleep(3)                                    # published while no recorder runs
        restarted = start_recorder(procs, router, run_id, out)
        for p in pubs:
            assert procs.wait(p, 120) == 0, procs.output(p)
        wait_stats(stats, lambda v: v.get("received", 0) > 0 and v.get("written", 0) >= 10, 30,
                   restarted, procs)
    procs.stop(restarted, signal.SIGINT)
    assert restarted.returncode == 0, procs.output(restarted)
    assert "missed 0" in procs.output(restarted) and "gaps 0" in procs.output(restarted)

    assert (run_dir / "log.mcap.unfinished").read_bytes() == killed   # the original bytes, kept
    assert (run_dir / "log.1.mcap").exists()
    with LogReader(run_dir) as log:
        runs = log.summary().segment_runs
    assert [r["segment"] for r in runs] == ["0", "1"] and runs[0]["incarnation"] != runs[1]["incarnation"]
    seqs = per_source_seqs(run_dir)
    # every message, once, in order: nothing lost to the kill or to the restart
    assert {k: v for k, v in seqs.items()} == {f"pub-{i}": list(range(count)) for i in range(2)}
    assert logged_keys(tmp_path / "first-recorder.mcap") <= logged_keys(run_dir)


@pytest.mark.timeout(120)
def test_full_disk_finishes_the_log_reports_and_stops_the_run(procs, router, run_id, tmp_path):
    from pbrl.process import EXIT_STOP_RUN

    disk = tmp_path / "disk"
    disk.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(disk)],
                             capture_output=True, text=True)
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs to fill: {mounted.stderr.strip()}")
    try:
        out = disk / "log.mcap"
        recorder = start_recorder(procs, router, run_id, out, "--disk-reserve-mb", "1")
        with Bus(BusConfig(connect=[router]), run_id, role="tester", process_id="tester") as bus:
            status = bus.subscribe(bus.topics.status("recorder", "recorder"), S.ProcessStatus)
            wait_member(bus, "recorder")
            pub = procs.start("-m", "pbrl.bus.loadgen", "--run", run_id, "--id", "pub-0", "--count",
                              "3000", "--steps", "20", "--connect", router, name="pub-0")
            assert procs.wait(recorder, 60) == EXIT_STOP_RUN, procs.output(recorder)
            failed = None
            deadline = time.monotonic() + 10
            while failed is None and time.monotonic() < deadline:
                got = status.get(timeout=0.5)
                if got is not None and got.msg.state == S.ProcessStatus.FAILED:
                    failed = got.msg
            procs.stop(pub)
        assert failed is not None and "disk full" in failed.detail, failed
        assert f"the log ends at {out}" in failed.detail
        assert not (disk / "log.mcap.reserve").exists()
        seqs = per_source_seqs(out)
        # a valid, indexed log of every message before the disk filled: 3 MB of ~5.8 KB chunks
        assert len(seqs["pub-0"]) > 300 and seqs["pub-0"] == list(range(len(seqs["pub-0"])))
    finally:
        subprocess.run(["umount", "-l", str(disk)], check=False)


def test_a_stop_as_the_log_is_created_still_finishes_it(procs, router, run_id, tmp_path):
    """SIGINT the moment the segment file appears (before the recorder says it is recording):
    the log is finished and indexed, not left for `pbrl log recover`."""
    for attempt in range(3):
        out = tmp_path / f"log{attempt}.mcap"
        rec = start_recorder(procs, router, run_id, out)
        deadline = time.monotonic() + 60
        while not out.exists():
            assert time.monotonic() < deadline and rec.poll() is None, procs.output(rec)
            time.sleep(0.001)
        rec.send_signal(signal.SIGINT)
        assert procs.wait(rec, 60) == 0, procs.output(rec)
        with LogReader(out) as log:   # raises LogError on an unfinished segment
            assert log.summary() is not None
        assert not (tmp_path / f"log{attempt}.mcap.unfinished").exists()
