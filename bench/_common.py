"""What the benchmarks share: free ports, a cluster of pbrl processes (a router on a free port,
roles as subprocesses, all killed on exit), the machine's description and the report format.

Run a benchmark as ``python bench/NAME.py``; each puts the repository root first on sys.path so
that ``bench/reward_service.py`` does not shadow the ``reward_service`` package."""

from __future__ import annotations

import json
import os
import platform
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterable, Sequence

from pbrl.bus.ports import free_port, wait_for_port  # noqa: F401  (re-exported for the benchmarks)


def machine() -> str:
    return f"{platform.node()} {platform.machine()} {os.cpu_count()} cores"


def report(result: dict, json_path: str | None) -> None:
    """Print the figures one per line and, given a path, write them as JSON."""
    for k, v in result.items():
        print(f"{k:32} {v}")
    if json_path:
        with open(json_path, "w") as f:
            json.dump(result, f, indent=2)


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds a live process has used so far, all its threads together."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def pin(pid: int, cpus: Iterable[int]) -> None:
    """Restrict every thread of a process (and the threads it starts later) to ``cpus``."""
    cpus = set(cpus)
    try:
        tids = [int(t) for t in os.listdir(f"/proc/{pid}/task")]
    except FileNotFoundError:
        return
    for tid in tids:
        try:
            os.sched_setaffinity(tid, cpus)
        except (ProcessLookupError, OSError):
            pass  # a thread that ended meanwhile


class Cluster:
    """A router and roles as subprocesses. By default the router listens on a free loopback port;
    ``listen``/``endpoint`` and the ``prefix`` of a command (e.g. ``ip netns exec NS``) place
    processes elsewhere, ``connect`` gives a role another endpoint of the same router."""

    def __init__(self, log_dir: str, endpoint: str | None = None, listen: str | None = None,
                 router_prefix: Sequence[str] = (), certs: str | None = None):
        """``certs``: a pbrl certs folder holding every identity the bench will start: the router
        listens on TLS with the access control of pbrl.security.acl, each role joins with ``--certs``."""
        self.certs = certs
        self.endpoint = endpoint or f"{'tls' if certs else 'tcp'}/127.0.0.1:{free_port()}"
        self.log_dir = log_dir
        self.procs: list[subprocess.Popen] = []
        acl = ["--acl", certs] if certs else []
        self.router = self.start("router", "router", "--listen", listen or self.endpoint, *acl,
                                 bus=False, prefix=router_prefix)
        try:
            self._wait_for_router(30.0)
        except BaseException:
            self.close()
            raise

    def _wait_for_router(self, timeout: float) -> None:
        """Until the router accepts connections at ``endpoint`` (tcp/HOST:PORT), at most ``timeout``."""
        host, port = self.endpoint.split("/", 1)[1].rsplit(":", 1)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with socket.socket() as s:
                if s.connect_ex((host, int(port))) == 0:
                    time.sleep(0.2)
                    return
            if self.router.poll() is not None:
                break
            time.sleep(0.05)
        raise RuntimeError(f"the router did not listen on {self.endpoint} within {timeout:.0f} s "
                           f"(see {self.log_dir}/router.log)")

    def start(self, name: str, *args: str, bus: bool = True, prefix: Sequence[str] = (),
              connect: str | None = None) -> subprocess.Popen:
        cmd = [*prefix, sys.executable, "-m", "pbrl.cli", *args] + (
            ["--connect", connect or self.endpoint] if bus else [])
        if bus and self.certs:
            cmd += ["--certs", self.certs]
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
