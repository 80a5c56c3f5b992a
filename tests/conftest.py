"""Fixtures that start real processes and always stop them by PID, also when a test fails."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for_port(port: int, timeout: float = 15.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise TimeoutError(f"nothing listened on 127.0.0.1:{port} within {timeout} s")


class Processes:
    """Starts commands in their own process groups; ``stop_all`` ends every one of them."""

    def __init__(self, log_dir: Path):
        self.log_dir = log_dir
        self.started: list[subprocess.Popen] = []

    def start(self, *args: str, name: str | None = None, env: dict | None = None) -> subprocess.Popen:
        """``python ARGS...`` (this interpreter)."""
        return self.command([sys.executable, *args], name=name, env=env)

    def command(self, argv: list[str], name: str | None = None, env: dict | None = None) -> subprocess.Popen:
        name = name or f"proc{len(self.started)}"
        out = open(self.log_dir / f"{name}.out", "wb")
        proc = subprocess.Popen(
            argv, stdout=out, stderr=subprocess.STDOUT, cwd=REPO,
            start_new_session=True, env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})},
        )
        proc.log_path = self.log_dir / f"{name}.out"  # type: ignore[attr-defined]
        self.started.append(proc)
        return proc

    def pbrl(self, *args: str, name: str | None = None, env: dict | None = None) -> subprocess.Popen:
        return self.start("-m", "pbrl.cli", *args, name=name, env=env)

    @staticmethod
    def output(proc: subprocess.Popen) -> str:
        return proc.log_path.read_text(errors="replace")  # type: ignore[attr-defined]

    def wait(self, proc: subprocess.Popen, timeout: float) -> int:
        try:
            return proc.wait(timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(
                f"{proc.args} still running after {timeout} s; output:\n{self.output(proc)[-3000:]}"
            ) from None

    def stop(self, proc: subprocess.Popen, sig: int = signal.SIGTERM, timeout: float = 10.0) -> None:
        if proc.poll() is None:
            try:
                os.killpg(proc.pid, sig)
            except ProcessLookupError:
                return
            try:
                proc.wait(timeout)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(5)

    def stop_all(self) -> None:
        for proc in reversed(self.started):
            self.stop(proc)


@pytest.fixture
def procs(tmp_path):
    p = Processes(tmp_path)
    try:
        yield p
    finally:
        p.stop_all()


@pytest.fixture
def run_id() -> str:
    return "t" + uuid.uuid4().hex[:10]


@pytest.fixture
def router(procs):
    """A pbrl router on a free loopback port; yields its endpoint."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    procs.pbrl("router", "--listen", endpoint, name="router")
    wait_for_port(port)
    return endpoint
