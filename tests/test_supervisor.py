"""The supervisor restarts a role that stops answering: its liveliness token is gone (here: a
process frozen with SIGSTOP, whose zenoh session the router drops at the end of its lease); it
forgives restarts after a healthy stretch, gives up with the role's last log lines, and never
restarts a role that exits with EXIT_STOP_RUN."""

from __future__ import annotations

import os
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest
import yaml

from conftest import free_port, wait_for_port
from deploy.supervisor import LOG_TAIL_LINES, Child, Supervisor
from pbrl.bus.session import Bus
from pbrl.config import BusConfig
from pbrl.process import EXIT_STOP_RUN

LEASE_MS = 1000


@pytest.mark.timeout(120)
def test_a_frozen_role_loses_its_token_and_is_killed_and_restarted(procs, tmp_path, run_id):
    zenoh_cfg = tmp_path / "lease.json5"
    zenoh_cfg.write_text('{ transport: { link: { tx: { lease: %d, keep_alive: 4 } } } }' % LEASE_MS)
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    (tmp_path / "run.yaml").write_text(yaml.safe_dump({"zenoh_config": str(zenoh_cfg), "connect": [endpoint]}))
    procs.pbrl("router", "--config", str(tmp_path / "run.yaml"), "--listen", endpoint, name="router")
    wait_for_port(port)
    labeler = Child("labeler-oracle", "labeler", ["labeler", "--run", run_id, "--teacher", "oracle",
                                                   "--config", str(tmp_path / "run.yaml")])
    with Bus(BusConfig(connect=[endpoint], zenoh_config=str(zenoh_cfg)), run_id, "supervisor", "test") as bus:
        sup = Supervisor([labeler], run_id, tmp_path / "logs", bus=bus, backoff_s=0.1,
                         liveliness_timeout_s=2.0)
        sup.start()
        try:
            assert sup.wait_alive(labeler, 30), (tmp_path / "logs" / "labeler-oracle.log").read_text()
            first = labeler.proc.pid
            os.kill(first, signal.SIGSTOP)
            deadline = time.monotonic() + 60
            while labeler.restarts == 0 or labeler.state != "running":
                assert time.monotonic() < deadline, sup.events
                sup.poll()
                time.sleep(0.2)
            assert labeler.proc.pid != first
            assert labeler.exit_codes == [-signal.SIGKILL]
            assert any("lost its liveliness token" in e for e in sup.events), sup.events
            assert sup.wait_alive(labeler, 30), "the restarted labeler did not rejoin"
            assert not sup.failed
        finally:
            sup.stop()
    assert labeler.proc.returncode is not None


DYING_ROLE = str(Path(__file__).with_name("procs") / "dying_role.py")


@dataclass
class ScriptChild(Child):
    """A child that runs tests/procs/dying_role.py instead of a ``pbrl`` role; it holds no
    liveliness token, so it is healthy while its process lives."""

    @property
    def announces(self) -> bool:
        return False

    def command(self, run: str) -> list[str]:
        return [sys.executable, DYING_ROLE, *self.argv]


def supervise_until(sup: Supervisor, done, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while not done():
        assert time.monotonic() < deadline, sup.events
        sup.poll()
        time.sleep(0.05)


@pytest.mark.timeout(60)
def test_restarts_are_forgiven_after_a_healthy_stretch(tmp_path):
    role = ScriptChild("flaky", "actor", ["--live-s", "1.5", "--status", "1"])
    sup = Supervisor([role], "r", tmp_path / "logs", max_restarts=2, backoff_s=0.05,
                     restart_reset_s=0.5)
    sup.start()
    try:
        supervise_until(sup, lambda: len(role.exit_codes) >= 5 or sup.failed, 40)
        assert not sup.failed, sup.failed
        assert role.exit_codes[:5] == [1] * 5   # 4 restarts so far, more than max_restarts
        assert any("restart(s) are forgiven" in e for e in sup.events), sup.events
    finally:
        sup.stop()


@pytest.mark.timeout(60)
def test_a_role_that_keeps_dying_fails_the_run_with_its_last_log_lines(tmp_path):
    role = ScriptChild("broken", "actor", ["--lines", "30", "--status", "1"])
    sup = Supervisor([role], "r", tmp_path / "logs", max_restarts=2, backoff_s=0.05,
                     restart_reset_s=300)
    sup.start()
    try:
        supervise_until(sup, lambda: sup.failed, 40)
    finally:
        sup.stop()
    assert role.exit_codes == [1, 1, 1] and role.state == "failed"
    assert sup.failed.startswith("broken exited with status 1 after 2 restarts"), sup.failed
    tail = sup.failed.split("last lines of broken's log:\n", 1)[1].splitlines()
    assert tail == [f"line {i:02d}" for i in range(30 - LOG_TAIL_LINES, 30)], sup.failed


@pytest.mark.timeout(60)
def test_a_role_that_exits_stop_run_is_not_restarted_and_stops_the_run(tmp_path):
    role = ScriptChild("reward-service", "reward-service",
                       ["--status", str(EXIT_STOP_RUN), "--last-words", "journal needs a repair"])
    sup = Supervisor([role], "r", tmp_path / "logs", max_restarts=3, backoff_s=0.05)
    sup.start()
    try:
        supervise_until(sup, lambda: sup.failed, 40)
        for _ in range(10):   # and it stays down
            sup.poll()
            time.sleep(0.05)
    finally:
        sup.stop()
    assert role.exit_codes == [EXIT_STOP_RUN] and role.restarts == 0 and role.state == "failed"
    assert "reward-service exited with status 3: it asked to stop the run" in sup.failed
    assert sup.failed.endswith("line 00\njournal needs a repair"), sup.failed
