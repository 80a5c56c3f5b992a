"""`pbrl local` is private to its user: the bus is a unix socket in the run folder (mode 0700), so
a process of another uid cannot connect, while a role started by hand from the run folder's
config joins."""

from __future__ import annotations

import os
import shutil
import stat
import subprocess
import tempfile
from pathlib import Path

import pytest
import yaml

from conftest import TINY, wait_for
from pbrl.bus import schema as S
from pbrl.bus.session import Bus
from pbrl.config import BusConfig

OTHER_UID = 65534   # nobody
CONNECT = ("import socket, sys\n"
           "s = socket.socket(socket.AF_UNIX)\n"
           "try:\n    s.connect(sys.argv[1])\nexcept OSError as exc:\n"
           "    print(type(exc).__name__, exc); sys.exit(1)\nprint('connected')\n")


def _other_uid_unavailable() -> str:
    if os.geteuid() != 0:
        return "switching to another uid needs root"
    if not Path("/usr/bin/python3").exists():
        return "no /usr/bin/python3 that another uid can run"
    try:
        done = subprocess.run(["/usr/bin/python3", "-c", "print(1)"], user=OTHER_UID, group=OTHER_UID,
                              capture_output=True, timeout=30)
    except (OSError, subprocess.SubprocessError) as exc:
        return f"cannot run a process as uid {OTHER_UID}: {exc}"
    return "" if done.returncode == 0 else f"uid {OTHER_UID} cannot run /usr/bin/python3"


def _connect_as(uid: int | None, path: Path) -> subprocess.CompletedProcess:
    ids = {"user": uid, "group": uid} if uid is not None else {}
    return subprocess.run(["/usr/bin/python3", "-c", CONNECT, str(path)], capture_output=True,
                          text=True, timeout=30, **ids)


@pytest.mark.timeout(300)
def test_another_uid_cannot_join_a_local_run_and_a_role_from_the_run_folder_can(procs):
    reason = _other_uid_unavailable()
    if reason:
        pytest.skip(reason)
    # runs under a folder every user may traverse, so that the run folder's own mode is the barrier
    base = Path(tempfile.mkdtemp(prefix="pbrl-private-", dir="/tmp"))
    os.chmod(base, 0o755)
    try:
        run_dir = base / "runs" / "private"
        p = procs.pbrl("local", "--runs-dir", str(base / "runs"), "--run", "private", *TINY,
                       "--reward", "env", "--steps", "2500", name="local-private")
        socket_path = run_dir / "bus"
        wait_for(lambda: socket_path.exists() and _connect_as(None, socket_path).returncode == 0, 60,
                 "the run's socket")
        assert stat.S_IMODE(run_dir.stat().st_mode) == 0o700
        os.chmod(socket_path, 0o777)    # even a socket anyone may write is out of reach
        refused = _connect_as(OTHER_UID, socket_path)
        assert refused.returncode == 1 and "PermissionError" in refused.stdout, refused.stdout + refused.stderr
        # this user's role started by hand reads the bus settings from the run folder
        config = yaml.safe_load((run_dir / "config.yaml").read_text())
        assert config["connect"] == [f"unixsock-stream/{socket_path.resolve()}"]
        with Bus(BusConfig(connect=config["connect"]), "private", "supervisor", "by-hand") as bus:
            metrics = bus.subscribe(bus.topics.metrics("*"), S.Metrics)
            assert metrics.get(timeout=30) is not None
        assert procs.wait(p, 240) == 0, procs.output(p)[-3000:]
    finally:
        shutil.rmtree(base, ignore_errors=True)
