"""The supervisor restarts a role that stops answering: its liveliness token is gone (here: a
process frozen with SIGSTOP, whose zenoh session the router drops at the end of its lease)."""

from __future__ import annotations

import os
import signal
import time

import pytest
import yaml

from conftest import free_port, wait_for_port
from deploy.supervisor import Child, Supervisor
from pbrl.bus import Bus
from pbrl.config import BusConfig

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
