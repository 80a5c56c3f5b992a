"""The reward service's journal on real files: a torn end is cut off, damage with intact records
after it stops the service until `pbrl state repair`, a corrupt model.pb is ignored, and journals
written before the record marker still open.

The tests write their records themselves and keep that list as the reference; offsets come from the
documented frame sizes, not from the store."""

from __future__ import annotations

import json
import struct
import subprocess
import sys
import time
import zlib

import numpy as np
import pytest

from pbrl.bus import schema as S
from reward_service.queries import QueryBook
from reward_service.store import LABEL, LEASE, MAGIC, QUERY, JournalDamaged, StateStore, repair_journal
from conftest import REPO

MARKED_HEAD = 13   # magic, u32 length, u8 kind, u32 crc
OLD_HEAD = 9       # u32 length, u8 kind, u32 crc


def query(n: int) -> bytes:
    q = S.PreferenceQuery(query_id=f"q{n:07d}", env_id="Toy-v0", acquisition="uniform")
    for seg in (q.left, q.right):
        S.pack(np.full((5, 2), n, np.float32), seg.obs)
        S.pack(np.zeros((5, 1), np.float32), seg.action)
        S.pack(np.arange(5, dtype=np.float32), seg.env_reward)
    return S.encode(q)


def label(n: int, choice=S.Choice.LEFT) -> bytes:
    return S.encode(S.Label(query_id=f"q{n:07d}", labeler_id="lab", choice=choice, teacher="oracle"))


def lease(n: int) -> bytes:
    return json.dumps({"q": f"q{n:07d}", "l": "lab", "exp": 1}).encode()


# six queries, four labelled (one with SKIP), a lease on a fifth
RECORDS = [(QUERY, query(0)), (QUERY, query(1)), (LABEL, label(0)), (QUERY, query(2)), (LABEL, label(1)),
           (QUERY, query(3)), (QUERY, query(4)), (LABEL, label(2, S.Choice.SKIP)), (LABEL, label(3)),
           (LEASE, lease(4)), (QUERY, query(5))]


def offsets(records, head=MARKED_HEAD) -> list[int]:
    out, pos = [], 0
    for _, payload in records:
        out.append(pos)
        pos += head + len(payload)
    return out


def write_journal(state, records) -> bytes:
    store = StateStore(state)
    store.append(records)
    store.close()
    return (state / "journal").read_bytes()


def flip(path, offset: int, count: int = 4) -> bytes:
    data = bytearray(path.read_bytes())
    for i in range(offset, offset + count):
        data[i] ^= 0xFF
    path.write_bytes(bytes(data))
    return bytes(data)


def pbrl(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pbrl.cli", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=120)


def start_service(procs, router, run_id, state, name="reward"):
    """The real service; returns its output once it is ready."""
    proc = procs.pbrl("reward-service", "--run", run_id, "--connect", router, "--state-dir", str(state),
                      "--set", "train_every_labels=1000", name=name)
    deadline = time.monotonic() + 60
    while "ready" not in procs.output(proc):
        assert proc.poll() is None, procs.output(proc)
        assert time.monotonic() < deadline, "reward service did not start:\n" + procs.output(proc)
        time.sleep(0.05)
    return procs.output(proc)


@pytest.mark.timeout(180)
def test_damage_in_the_middle_stops_the_service_until_pbrl_state_repair(procs, router, run_id, tmp_path):
    state = tmp_path / "state"
    write_journal(state, RECORDS)
    journal = state / "journal"
    bad = 4   # the label of q0000001
    start = offsets(RECORDS)[bad]
    end = start + MARKED_HEAD + len(RECORDS[bad][1])
    damaged = flip(journal, start + MARKED_HEAD + 3)

    refused = pbrl("reward-service", "--run", run_id, "--state-dir", str(state))
    assert refused.returncode == 3, refused.stderr
    assert f"{journal} is damaged at byte offset {start}" in refused.stderr
    assert f"pbrl state repair {state}" in refused.stderr
    assert journal.read_bytes() == damaged and sorted(p.name for p in state.iterdir()) == ["journal", "lock"]

    repaired = pbrl("state", "repair", str(state))
    assert repaired.returncode == 0, repaired.stderr
    assert "kept 10 intact records (6 queries, 3 labels, 1 leases)" in repaired.stdout
    assert f"dropped bytes {start}..{end} ({end - start} bytes)" in repaired.stdout
    [original] = state.glob("journal.damaged-*")
    assert original.read_bytes() == damaged and str(original) in repaired.stdout
    assert StateStore.read_records(journal) == RECORDS[:bad] + RECORDS[bad + 1:]

    out = start_service(procs, router, run_id, state)
    # q0000001 lost its label: pending again with q0000004 and q0000005
    assert "3 queries pending, 3 answers (2 trainable)" in out, out


def test_a_query_lost_to_damage_keeps_its_id_from_being_issued_again(tmp_path):
    write_journal(tmp_path, RECORDS)
    flip(tmp_path / "journal", offsets(RECORDS)[3] + MARKED_HEAD + 5)   # q0000002: 5 queries are left
    report = repair_journal(tmp_path)
    assert [d.start for d in report.dropped] == [offsets(RECORDS)[3]]
    book = QueryBook(StateStore(tmp_path))
    assert sorted(book.pending) == ["q0000004", "q0000005"] and book.answered == 3   # q0000002's SKIP is ignored
    assert book.next_ids(1) == ["q0000006"]


@pytest.mark.parametrize("how", ["cut short", "last record flipped"])
def test_a_torn_tail_is_cut_off_automatically(tmp_path, how):
    data = write_journal(tmp_path, RECORDS)
    last = offsets(RECORDS)[-1]
    if how == "cut short":
        (tmp_path / "journal").write_bytes(data[:-7])
    else:
        flip(tmp_path / "journal", len(data) - 20)
    size = (tmp_path / "journal").stat().st_size
    store = StateStore(tmp_path)
    assert [(r.kind, r.payload) for r in store.records] == RECORDS[:-1]
    assert store.torn_bytes == size - last
    store.close()
    assert (tmp_path / "journal").read_bytes() == data[:last]


def test_a_journal_whose_only_record_is_torn_starts_again_in_the_marked_format(tmp_path):
    data = write_journal(tmp_path, RECORDS[:1])
    (tmp_path / "journal").write_bytes(data[:-5])
    store = StateStore(tmp_path)
    assert store.records == [] and store.torn_bytes == len(data) - 5
    store.append(RECORDS[:1])
    store.close()
    assert (tmp_path / "journal").read_bytes() == data


def test_a_record_with_a_good_crc_that_does_not_decode_is_damage(tmp_path):
    garbage = (LABEL, b"not a label")
    for where in (3, len(RECORDS)):   # in the middle, and as the last record: no torn write makes a good CRC
        state = tmp_path / str(where)
        records = RECORDS[:where] + [garbage] + RECORDS[where:]
        before = write_journal(state, records)
        with pytest.raises(JournalDamaged, match=rf"byte offset {offsets(records)[where]} .*label record that "
                                                 r"does not decode"):
            StateStore(state)
        assert (state / "journal").read_bytes() == before
        report = repair_journal(state)
        assert len(report.dropped) == 1 and "does not decode" in report.dropped[0].reason
        assert StateStore.read_records(state / "journal") == RECORDS


def test_repair_refuses_a_directory_in_use_and_leaves_an_intact_journal_alone(tmp_path):
    data = write_journal(tmp_path, RECORDS)
    flip(tmp_path / "journal", offsets(RECORDS)[2] + MARKED_HEAD)
    damaged = (tmp_path / "journal").read_bytes()
    (tmp_path / "journal").write_bytes(data)
    running = StateStore(tmp_path)
    (tmp_path / "journal").write_bytes(damaged)   # damaged while the service runs
    busy = pbrl("state", "repair", str(tmp_path))
    assert busy.returncode == 2 and "in use by another reward service" in busy.stderr
    assert (tmp_path / "journal").read_bytes() == damaged
    running.close()

    (tmp_path / "journal").write_bytes(data)
    intact = pbrl("state", "repair", str(tmp_path))
    assert intact.returncode == 0 and "no damage, 11 intact records; nothing changed" in intact.stdout
    assert not list(tmp_path.glob("journal.damaged-*"))


@pytest.mark.timeout(120)
def test_a_corrupt_model_pb_is_ignored_with_a_warning(procs, router, run_id, tmp_path):
    write_journal(tmp_path, RECORDS)
    (tmp_path / "model.pb").write_bytes(b"\x0a\x03abc not a snapshot")
    out = start_service(procs, router, run_id, tmp_path)
    assert "model.pb is not a usable model" in out and "refit from the labels" in out
    assert "2 queries pending, 4 answers (3 trainable), model v-" in out


def old_frame(kind: int, payload: bytes) -> bytes:
    return struct.pack("<IBI", len(payload), kind, zlib.crc32(payload)) + payload


def parse_old(data: bytes) -> list[tuple[int, bytes]]:
    out, pos = [], 0
    while pos < len(data):
        length, kind, crc = struct.unpack_from("<IBI", data, pos)
        payload = data[pos + OLD_HEAD:pos + OLD_HEAD + length]
        assert zlib.crc32(payload) == crc
        out.append((kind, payload))
        pos += OLD_HEAD + length
    return out


def test_an_old_format_journal_opens_and_is_appended_to_in_its_format(tmp_path):
    old = b"".join(old_frame(kind, payload) for kind, payload in RECORDS)
    (tmp_path / "journal").write_bytes(old + old_frame(LABEL, label(4))[:-3])   # with a torn tail
    store = StateStore(tmp_path)
    assert [(r.kind, r.payload) for r in store.records] == RECORDS
    assert store.torn_bytes == OLD_HEAD + len(label(4)) - 3
    store.append([(LABEL, label(5))])
    store.close()
    data = (tmp_path / "journal").read_bytes()
    assert data.startswith(old) and parse_old(data) == RECORDS + [(LABEL, label(5))]


def test_damage_in_an_old_format_journal_is_found_and_repair_upgrades_it(tmp_path):
    (tmp_path / "journal").write_bytes(b"".join(old_frame(kind, payload) for kind, payload in RECORDS))
    damaged_at = offsets(RECORDS, OLD_HEAD)[5]
    flip(tmp_path / "journal", damaged_at + 2)   # the length of q0000003
    with pytest.raises(JournalDamaged, match=f"byte offset {damaged_at} "):
        StateStore(tmp_path)
    repair_journal(tmp_path)
    repaired = (tmp_path / "journal").read_bytes()
    assert repaired.startswith(MAGIC) and StateStore.read_records(tmp_path / "journal") == RECORDS[:5] + RECORDS[6:]
