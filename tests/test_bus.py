"""Two real OS processes exchange every message type over zenoh on loopback."""

from __future__ import annotations

import time

import numpy as np
import pytest

from pbrl.bus import schema as S
from pbrl.bus.session import Bus
from pbrl.config import BusConfig, ConfigError
from pbrl.bus.topics import schema_for

from conftest import free_port, wait_for_port
from messages import examples
from test_schema import without_header


def wait_ready(procs, proc, timeout=20.0):
    deadline = time.monotonic() + timeout
    while "ready" not in procs.output(proc):
        assert proc.poll() is None, procs.output(proc)
        assert time.monotonic() < deadline, "echo process did not start"
        time.sleep(0.05)


@pytest.fixture(params=["client-via-router", "peer-to-peer"])
def two_processes(request, procs, run_id):
    """Starts the echo process; yields the BusConfig for this (the test's) process."""
    if request.param == "client-via-router":
        port = free_port()
        endpoint = f"tcp/127.0.0.1:{port}"
        procs.pbrl("router", "--listen", endpoint, name="router")
        wait_for_port(port)
        echo = procs.start("tests/procs/echo.py", "--run", run_id, "--connect", endpoint, name="echo")
        mine = BusConfig(mode="client", connect=[endpoint])
    else:
        port = free_port()
        endpoint = f"tcp/127.0.0.1:{port}"
        echo = procs.start("tests/procs/echo.py", "--run", run_id, "--mode", "peer",
                           "--listen", endpoint, "--connect", f"tcp/127.0.0.1:{free_port()}", name="echo")
        mine = BusConfig(mode="peer", connect=[endpoint])
    wait_ready(procs, echo)
    return mine, echo


@pytest.mark.timeout(90)
def test_every_message_type_crosses_between_processes(two_processes, run_id, procs):
    cfg, echo = two_processes
    sent = {k: v for k, v in examples().items() if "#" not in k and k != "reward/predict"}
    with Bus(cfg, run_id, role="tester", process_id="tester") as bus:
        echoed = bus.inbox(f"pbrl/{run_id}-echo/**", capacity=64)
        deadline = time.monotonic() + 20
        while not bus.members("echo"):
            assert time.monotonic() < deadline, "echo's liveliness token never appeared"
            time.sleep(0.05)
        time.sleep(0.3)  # the echo's subscription reaches this session
        pubs = {rel: bus.publisher(bus.topics.key(rel)) for rel in sent}
        for rel, msg in sent.items():
            pubs[rel].put(msg)

        got = {}
        deadline = time.monotonic() + 20
        while set(sent) - set(got) and time.monotonic() < deadline:
            sample = echoed.get(timeout=0.5)
            if sample is None:
                continue
            rel = str(sample.key_expr).split("/", 2)[2]
            if rel in sent:
                got[rel] = S.decode(sample.payload.to_bytes(), schema_for(rel), str(sample.key_expr))
        assert set(got) == set(sent), f"not echoed: {set(sent) - set(got)}\n{procs.output(echo)}"
        for rel, msg in got.items():
            assert without_header(msg) == without_header(sent[rel]), rel
            assert msg.header.source_id == "echo-0" and msg.header.seq == 0

        # queryables: request/reply types
        request = examples()["reward/predict"]
        replies = bus.query(bus.topics.reward_predict, S.RewardPredictReply, request, timeout=5)
        assert len(replies) == 1
        np.testing.assert_allclose(S.unpack(replies[0].msg.mean),
                                   S.unpack(request.obs).sum(axis=1), rtol=1e-6)
        assert replies[0].msg.model_version == 5
        latest = bus.query(bus.topics.policy_latest, S.PolicyWeights, timeout=5)
        assert [r.msg.version for r in latest] == [12]
        query = bus.query(bus.topics.queries_next("tester"), S.PreferenceQuery, timeout=5)
        assert [r.msg.query_id for r in query] == ["q-000042"]

        # liveliness: the echo's token goes away when it stops
        assert bus.members("echo") == [bus.topics.status("echo", "echo-0")]
        procs.stop(echo)
        deadline = time.monotonic() + 10
        while bus.members("echo"):
            assert time.monotonic() < deadline, "token outlived its process"
            time.sleep(0.1)


def test_bus_keys_come_from_a_config_file_and_flags_override(tmp_path):
    import argparse

    from pbrl.config import add_bus_arguments, bus_config_from_args

    cfg_file = tmp_path / "bus.yaml"
    cfg_file.write_text("mode: peer\nconnect: [tcp/10.0.0.1:7447]\nlisten: tcp/0.0.0.0:7448\nlr: 3e-4\n")
    parser = argparse.ArgumentParser()
    add_bus_arguments(parser)
    cfg = bus_config_from_args(parser.parse_args(["--config", str(cfg_file)]))
    assert (cfg.mode, cfg.connect, cfg.listen) == ("peer", ["tcp/10.0.0.1:7447"], ["tcp/0.0.0.0:7448"])
    cfg = bus_config_from_args(parser.parse_args(
        ["--config", str(cfg_file), "--mode", "client", "--connect", "tcp/127.0.0.1:1", "--connect", "tcp/127.0.0.1:2"]))
    assert (cfg.mode, cfg.connect) == ("client", ["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"])
    cfg_file.write_text("- not\n- a mapping\n")
    with pytest.raises(ConfigError, match="must hold a mapping"):
        bus_config_from_args(parser.parse_args(["--config", str(cfg_file)]))
    with pytest.raises(ConfigError, match="cannot read config file"):
        bus_config_from_args(parser.parse_args(["--config", str(tmp_path / "missing.yaml")]))


def test_bad_endpoint_is_a_clear_config_error():
    with pytest.raises(ConfigError, match="needs a protocol"):
        BusConfig(connect=["127.0.0.1:7447"])
    with pytest.raises(ConfigError, match="mode 'server' is not one of"):
        BusConfig(mode="server")


@pytest.mark.timeout(60)
def test_close_does_not_hang_with_a_reader_blocked(run_id):
    """A consumer waiting on an inbox is released when the session closes."""
    import threading

    from pbrl.bus.session import BusClosed

    bus = Bus(BusConfig(mode="peer", connect=[], listen=[f"tcp/127.0.0.1:{free_port()}"]),
              run_id, role="tester", process_id="t")
    inbox = bus.inbox(bus.topics.everything)
    outcome = []

    def consume():
        try:
            while True:
                inbox.get(timeout=None)  # the process's own STOPPED status arrives first
        except BusClosed:
            outcome.append("closed")

    reader = threading.Thread(target=consume)
    reader.start()
    time.sleep(0.2)
    started = time.monotonic()
    bus.close()
    reader.join(5)
    assert outcome == ["closed"] and time.monotonic() - started < 5
