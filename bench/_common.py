"""What the benchmarks share: free ports, a cluster of pbrl processes (a router on a free port,
roles as subprocesses, all killed on exit), the machine's description and the report format.

Run a benchmark as ``python bench/NAME.py``; each puts the repository root first on sys.path so
that ``bench/reward_service.py`` does not shadow the ``reward_service`` package."""

from __future__ import annotations

import json
import os
import platform
import signal
import subprocess
import sys
import time

from pbrl.ports import free_port, wait_for_port  # noqa: F401  (re-exported for the benchmarks)


def machine() -> str:
    return f"{platform.node()} {platform.machine()} {os.cpu_count()} cores"


def report(result: dict, json_path: str | None) -> None:
    """Print the figures one per line and, given a path, write them as JSON."""
    for k, v in result.items():
        print(f"{k:32} {v}")
    if json_path:
        with open(json_path, "w") as f:
            json.dump(result, f, indent=2)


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
