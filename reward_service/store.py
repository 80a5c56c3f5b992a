"""The reward service's durable state: one append-only record file and the latest model.

``<state_dir>/journal`` holds records ``[magic "\\xffPBJ"][u32 length][u8 kind][u32 crc32][payload]``
(the CRC covers length, kind and payload): every query issued (PreferenceQuery with both segments),
every accepted label (Label) and every lease (JSON). Query and label records are fsync'd before
they take effect, so whatever the service acknowledged survives a kill -9. The magic lets a reader
find the next intact record after damaged bytes. Journals written before the magic existed
(``[u32 length][u8 kind][u32 crc32 of payload][payload]``) are read and appended to in that format;
``pbrl state repair`` rewrites one in the marked format.

When the journal is opened, damaged bytes at the end with no intact record after them (a write cut
short) are cut off. Damage with intact records after it, or a record whose payload does not decode
as its kind, stops the service (:class:`JournalDamaged`) until ``pbrl state repair DIR``
(:func:`repair_journal`) has rewritten the journal without the damage; the original stays beside it.

``<state_dir>/model.pb`` is the newest RewardModelSnapshot, replaced atomically, so the model
version keeps counting up across restarts; ``<state_dir>/env_steps`` the env steps seen so far, so
the label budget's rounds keep their clock. A lock file keeps a second service (or a repair) from
using the same directory.
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
import struct
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pbrl.bus.schema import Label, PreferenceQuery, decode

log = logging.getLogger(__name__)

QUERY, LABEL, LEASE = 1, 2, 3
KIND_NAMES = {QUERY: "query", LABEL: "label", LEASE: "lease"}
MAGIC = b"\xffPBJ"
_MARKED_HEAD = struct.Struct("<4sIBI")
_LENGTH_KIND = struct.Struct("<IB")
_OLD_HEAD = struct.Struct("<IBI")


class StateError(RuntimeError):
    """The state directory cannot be used (locked by another service, not writable, damaged)."""


class JournalDamaged(StateError):
    """The journal has damage that is not a torn end: only ``pbrl state repair`` may drop it."""


@dataclass
class Record:
    offset: int
    kind: int
    payload: bytes
    message: Any          # PreferenceQuery, Label or the lease's dict


@dataclass
class Damage:
    start: int
    end: int
    reason: str
    framed: bool = False  # an intact record (CRC fine) whose payload does not decode

    @property
    def size(self) -> int:
        return self.end - self.start


@dataclass
class JournalScan:
    size: int
    marked: bool          # the format with the magic (False: a journal written before it)
    records: list[Record] = field(default_factory=list)
    damage: list[Damage] = field(default_factory=list)

    @property
    def torn_tail(self) -> Damage | None:
        """Damaged bytes at the end with no intact record after them: a write cut short."""
        last = self.damage[-1] if self.damage else None
        return last if last is not None and not last.framed and last.end == self.size else None

    @property
    def inner_damage(self) -> list[Damage]:
        tail = self.torn_tail
        return [d for d in self.damage if d is not tail]


class StateStore:
    def __init__(self, state_dir: str | Path):
        self.dir = Path(state_dir)
        self._lock = _lock_dir(self.dir, "give each service its own --state-dir")
        self.path = self.dir / "journal"
        self.torn_bytes = 0
        try:
            scan = scan_journal(self.path)
            if scan.inner_damage:
                raise JournalDamaged(_damage_message(self.path, scan))
        except Exception:
            self._lock.close()
            raise
        self._cut_torn_tail(scan)
        self.records = scan.records
        self._marked = scan.marked or not scan.records   # a journal cut to nothing starts marked
        self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        _fsync_dir(self.dir)

    @staticmethod
    def read_records(path: Path) -> list[tuple[int, bytes]]:
        """(kind, payload) of every intact record of a journal (read-only: damage is left as it is)."""
        return [(r.kind, r.payload) for r in scan_journal(path).records]

    def _cut_torn_tail(self, scan: JournalScan) -> None:
        tail = scan.torn_tail
        if tail is None:
            return
        self.torn_bytes = tail.size
        log.warning("%s: cutting off %d bytes of a torn record at the end (byte %d on)",
                    self.path, tail.size, tail.start)
        with open(self.path, "r+b") as f:
            f.truncate(tail.start)
            os.fsync(f.fileno())

    def append(self, records: list[tuple[int, bytes]], sync: bool = True) -> None:
        """Append records in one write; with ``sync`` they are on disk when this returns."""
        frame = _marked_frame if self._marked else _old_frame
        view = memoryview(b"".join(frame(kind, payload) for kind, payload in records))
        while view:
            view = view[os.write(self._fd, view):]
        if sync:
            os.fsync(self._fd)

    def save_model(self, payload: bytes) -> None:
        tmp = self.dir / "model.pb.tmp"
        with open(tmp, "wb") as f:
            f.write(payload)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.dir / "model.pb")
        _fsync_dir(self.dir)

    def load_model(self) -> bytes | None:
        path = self.dir / "model.pb"
        return path.read_bytes() if path.exists() else None

    def save_env_steps(self, steps: int) -> None:
        """Env steps the service has seen in all its lives (the label budget's clock)."""
        tmp = self.dir / "env_steps.tmp"
        tmp.write_text(str(int(steps)))
        os.replace(tmp, self.dir / "env_steps")

    def load_env_steps(self) -> int:
        path = self.dir / "env_steps"
        try:
            return int(path.read_text())
        except (OSError, ValueError):
            return 0

    def close(self) -> None:
        os.close(self._fd)
        self._lock.close()


# ---------------------------------------------------------------------- reading

def scan_journal(path: Path) -> JournalScan:
    """Every intact, decodable record of a journal and every stretch of damage between them."""
    data = path.read_bytes() if path.exists() else b""
    marked = not data or _next_marked_record(data, 0) is not None
    record_at, next_record = (_marked_record_at, _next_marked_record) if marked else (_old_record_at, _next_old_record)
    scan = JournalScan(len(data), marked)
    pos = 0
    while pos < len(data):
        found = record_at(data, pos)
        if found is None:
            resume = next_record(data, pos + 1)
            end = len(data) if resume is None else resume
            scan.damage.append(Damage(pos, end, "bytes that are no intact record (marker, length or CRC wrong)"))
            pos = end
            continue
        kind, payload, end = found
        try:
            scan.records.append(Record(pos, kind, payload, _decode_payload(kind, payload, str(path))))
        except ValueError as exc:   # MessageError and JSONDecodeError are ValueErrors
            scan.damage.append(Damage(pos, end, f"a {KIND_NAMES.get(kind, f'kind {kind}')} record that does "
                                                f"not decode: {exc}", framed=True))
        pos = end
    return scan


def _decode_payload(kind: int, payload: bytes, where: str) -> Any:
    if kind == QUERY:
        return decode(payload, PreferenceQuery, where)
    if kind == LABEL:
        return decode(payload, Label, where)
    if kind == LEASE:
        lease = json.loads(payload)
        if not (isinstance(lease, dict) and isinstance(lease.get("q"), str) and isinstance(lease.get("l"), str)
                and isinstance(lease.get("exp"), int)):
            raise ValueError(f"lease record {payload[:80]!r} lacks q, l or exp")
        return lease
    raise ValueError(f"unknown record kind {kind}")


def _marked_record_at(data: bytes, pos: int) -> tuple[int, bytes, int] | None:
    """(kind, payload, end) of the marked-format record at ``pos``, or None if none is intact there."""
    if pos + _MARKED_HEAD.size > len(data):
        return None
    magic, length, kind, crc = _MARKED_HEAD.unpack_from(data, pos)
    start = pos + _MARKED_HEAD.size
    if magic != MAGIC or length > len(data) - start:
        return None
    payload = data[start:start + length]
    if zlib.crc32(payload, zlib.crc32(data[pos + 4:pos + 9])) != crc:
        return None
    return kind, payload, start + length


def _next_marked_record(data: bytes, pos: int) -> int | None:
    while (pos := data.find(MAGIC, pos)) >= 0:
        if _marked_record_at(data, pos) is not None:
            return pos
        pos += 1
    return None


def _old_record_at(data: bytes, pos: int) -> tuple[int, bytes, int] | None:
    if pos + _OLD_HEAD.size > len(data):
        return None
    length, kind, crc = _OLD_HEAD.unpack_from(data, pos)
    start = pos + _OLD_HEAD.size
    # the kind check skips most offsets before the CRC has to be computed
    if kind not in KIND_NAMES or length > len(data) - start:
        return None
    payload = data[start:start + length]
    return (kind, payload, start + length) if zlib.crc32(payload) == crc else None


def _next_old_record(data: bytes, pos: int) -> int | None:
    # without a marker every offset is a candidate; damage is rare and a resync short
    for candidate in range(pos, len(data) - _OLD_HEAD.size + 1):
        if _old_record_at(data, candidate) is not None:
            return candidate
    return None


def _marked_frame(kind: int, payload: bytes) -> bytes:
    length_kind = _LENGTH_KIND.pack(len(payload), kind)
    return MAGIC + length_kind + struct.pack("<I", zlib.crc32(payload, zlib.crc32(length_kind))) + payload


def _old_frame(kind: int, payload: bytes) -> bytes:
    return _OLD_HEAD.pack(len(payload), kind, zlib.crc32(payload)) + payload


def _damage_message(path: Path, scan: JournalScan) -> str:
    first, more = scan.inner_damage[0], len(scan.inner_damage) - 1
    return (f"{path} is damaged at byte offset {first.start} ({first.size} bytes: {first.reason})"
            + (f", and in {more} more place(s)" if more else "")
            + f"; {len(scan.records)} intact records surround the damage. The service does not start on it, "
            f"so that no acknowledged label is dropped and no query id issued twice. Repair it with "
            f"`pbrl state repair {path.parent}` (it keeps every intact record and the original file), "
            f"then start the service again")


# ---------------------------------------------------------------------- repair

@dataclass
class RepairReport:
    journal: Path
    kept: list[Record]
    dropped: list[Damage]
    original: Path | None     # where the damaged journal is now (None: nothing was changed)

    def lines(self) -> list[str]:
        if not self.dropped:
            return [f"{self.journal}: no damage, {len(self.kept)} intact records; nothing changed"]
        counts = [f"{sum(r.kind == kind for r in self.kept)} {plural}"
                  for kind, plural in ((QUERY, "queries"), (LABEL, "labels"), (LEASE, "leases"))]
        out = [f"{self.journal}: kept {len(self.kept)} intact records ({', '.join(counts)})"]
        out += [f"dropped bytes {d.start}..{d.end} ({d.size} bytes): {d.reason}" for d in self.dropped]
        out.append(f"the original journal is kept as {self.original}; the repaired one is {self.journal}, "
                   "the service can start on it")
        return out


def repair_journal(state_dir: str | Path) -> RepairReport:
    """Rewrite ``state_dir``'s journal with every intact record, in the marked format.

    The original stays as ``journal.damaged-<UTC time>`` (a hard link to its bytes); the repaired
    journal replaces ``journal`` atomically, so the service can start right after."""
    state = Path(state_dir)
    journal = state / "journal"
    if not journal.exists():
        raise StateError(f"{state} has no journal to repair")
    lock = _lock_dir(state, "stop it before repairing its state")
    try:
        scan = scan_journal(journal)
        if not scan.damage:
            return RepairReport(journal, scan.records, [], None)
        original = state / f"journal.damaged-{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}"
        tmp = state / "journal.repair-tmp"
        with open(tmp, "wb") as f:
            f.write(b"".join(_marked_frame(r.kind, r.payload) for r in scan.records))
            f.flush()
            os.fsync(f.fileno())
        os.link(journal, original)
        os.replace(tmp, journal)
        _fsync_dir(state)
        return RepairReport(journal, scan.records, scan.damage, original)
    finally:
        lock.close()


# ---------------------------------------------------------------------- files

def _lock_dir(state: Path, when_busy: str):
    """The directory's lock, held until the returned file is closed; ``when_busy`` ends the error
    raised while another process holds it."""
    try:
        state.mkdir(parents=True, exist_ok=True)
        lock = open(state / "lock", "w")
    except OSError as exc:
        raise StateError(f"state dir {state}: {exc.strerror}; pass a writable --state-dir") from None
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        lock.close()
        raise StateError(f"state dir {state} is in use by another reward service; {when_busy}") from None
    return lock


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
