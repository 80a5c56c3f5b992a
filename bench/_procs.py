"""Starting pbrl processes for benchmarks: a router on a free port, roles as subprocesses, all
killed on exit, and a bus session to read their metrics."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Cluster:
    def __init__(self, log_dir: str):
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.log_dir = log_dir
        self.procs: list[subprocess.Popen] = []
        self.start("router", "router", "--listen", self.endpoint, bus=False)
        time.sleep(0.5)

    def start(self, name: str, *args: str, bus: bool = True) -> subprocess.Popen:
        cmd = [sys.executable, "-m", "pbrl.cli", *args] + (["--connect", self.endpoint] if bus else [])
        out = open(os.path.join(self.log_dir, f"{name}.log"), "wb")
        p = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
        self.procs.append(p)
        return p

    def close(self) -> None:
        for p in reversed(self.procs):
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in self.procs:
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
