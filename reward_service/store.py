"""The reward service's durable state: one append-only record file and the latest model.

``<state_dir>/journal`` holds records ``[u32 length][u8 kind][u32 crc32][payload]``: every
query issued (PreferenceQuery with both segments), every accepted label (Label) and every lease
(JSON). Query and label records are fsync'd before they take effect, so whatever the service
acknowledged survives a kill -9; a torn record at the end (a write cut short) is cut off when the
journal is opened again. ``<state_dir>/model.pb`` is the newest RewardModelSnapshot, replaced
atomically, so the model version keeps counting up across restarts; ``<state_dir>/env_steps``
the env steps seen so far, so the label budget's rounds keep their clock.

A lock file keeps a second service from using the same directory.
"""

from __future__ import annotations

import fcntl
import logging
import os
import struct
import zlib
from pathlib import Path

log = logging.getLogger(__name__)

QUERY, LABEL, LEASE = 1, 2, 3
_HEAD = struct.Struct("<IBI")


class StateError(RuntimeError):
    """The state directory cannot be used (locked by another service, not writable)."""


class StateStore:
    def __init__(self, state_dir: str | Path):
        self.dir = Path(state_dir)
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
            self._lock = open(self.dir / "lock", "w")
        except OSError as exc:
            raise StateError(f"state dir {self.dir}: {exc.strerror}; pass a writable --state-dir") from None
        try:
            fcntl.flock(self._lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise StateError(f"state dir {self.dir} is in use by another reward service; "
                             "give each service its own --state-dir") from None
        self.path = self.dir / "journal"
        self.torn_bytes = 0
        self.records = self._read_and_repair()
        self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        _fsync_dir(self.dir)

    @staticmethod
    def read_records(path: Path) -> list[tuple[int, bytes]]:
        """The complete records of a journal (read-only: a torn end is left as it is)."""
        return _parse(path.read_bytes())[0] if path.exists() else []

    def _read_and_repair(self) -> list[tuple[int, bytes]]:
        if not self.path.exists():
            return []
        data = self.path.read_bytes()
        out, pos = _parse(data)
        if pos < len(data):
            self.torn_bytes = len(data) - pos
            log.warning("%s: cutting off %d bytes of a torn record at the end", self.path, self.torn_bytes)
            with open(self.path, "r+b") as f:
                f.truncate(pos)
                os.fsync(f.fileno())
        return out

    def append(self, records: list[tuple[int, bytes]], sync: bool = True) -> None:
        """Append records in one write; with ``sync`` they are on disk when this returns."""
        blob = b"".join(_HEAD.pack(len(p), kind, zlib.crc32(p)) + p for kind, p in records)
        view = memoryview(blob)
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


def _parse(data: bytes) -> tuple[list[tuple[int, bytes]], int]:
    """The complete records at the start of ``data`` and where they end."""
    out, pos = [], 0
    while pos + _HEAD.size <= len(data):
        length, kind, crc = _HEAD.unpack_from(data, pos)
        payload = data[pos + _HEAD.size:pos + _HEAD.size + length]
        if len(payload) < length or zlib.crc32(payload) != crc:
            break
        out.append((kind, payload))
        pos += _HEAD.size + length
    return out, pos


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
