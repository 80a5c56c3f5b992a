"""`pbrl launch`: roles on separate hosts — network namespaces joined by a veth pair — and a
link that goes down and comes back."""

from __future__ import annotations

import os
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest
import yaml

from conftest import ip, netns_unavailable
from deploy.launch import SSH, load_cluster
from pbrl.config import ConfigError
from pbrl.log.reader import LogReader

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def two_hosts():
    """Namespaces hub (10.213.7.1) and edge (10.213.7.2) joined by one veth pair."""
    reason = netns_unavailable()
    if reason:
        pytest.skip(reason)
    tag = uuid.uuid4().hex[:6]
    hub, edge = f"pbrl-hub-{tag}", f"pbrl-edge-{tag}"
    vh, ve = f"vh{tag}", f"ve{tag}"
    for ns in (hub, edge):
        subprocess.run(["ip", "netns", "add", ns], check=True)
    try:
        ip("link", "add", vh, "type", "veth", "peer", "name", ve)
        ip("link", "set", vh, "netns", hub)
        ip("link", "set", ve, "netns", edge)
        for ns, dev, addr in ((hub, vh, "10.213.7.1/24"), (edge, ve, "10.213.7.2/24")):
            ip("addr", "add", addr, "dev", dev, ns=ns)
            ip("link", "set", dev, "up", ns=ns)
            ip("link", "set", "lo", "up", ns=ns)
        yield {"hub": hub, "edge": edge, "edge_dev": ve, "hub_addr": "10.213.7.1"}
    finally:
        for ns in (hub, edge):
            pids = subprocess.run(["ip", "netns", "pids", ns], capture_output=True, text=True).stdout.split()
            for pid in pids:
                try:
                    os.kill(int(pid), 9)
                except (ProcessLookupError, ValueError):
                    pass
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)


def _label_count(state: Path) -> int:
    from reward_service.store import LABEL, StateStore

    return sum(kind == LABEL for kind, _ in StateStore.read_records(state / "journal"))


@pytest.mark.timeout(420)
def test_run_across_two_hosts_survives_a_link_going_down(procs, tmp_path, two_hosts, run_id):
    port = 17447
    endpoint = f"tls/{two_hosts['hub_addr']}:{port}"   # per-role certificates and the ACL
    settings = {
        "learner": {"algo": "sac", "env": "Pendulum-v1", "reward": "model", "total_env_steps": 5000,
                    "eval_every_steps": 2500, "eval_episodes": 2, "publish_every_updates": 200,
                    "sac": {"hidden": [64, 64], "learning_starts": 1000}},
        "actor": {"env": "Pendulum-v1", "seed_steps": 1000},
        "reward_service": {"budget_total": 60, "budget_per_round": 15, "round_every_steps": 1000,
                           "epochs": 30},
    }
    (tmp_path / "run.yaml").write_text(yaml.safe_dump(settings))
    cluster = {
        "run": run_id, "connect": endpoint, "config": str(tmp_path / "run.yaml"),
        "restart_backoff_s": 0.5, "certs": str(tmp_path / "certs"),
        "hosts": {
            "hub": {"roles": [
                {"role": "router", "args": ["--listen", endpoint]},
                {"role": "recorder", "args": ["--out", str(tmp_path / "log.mcap")]},
                {"role": "reward-service", "args": ["--state-dir", str(tmp_path / "state")]},
                {"role": "learner"},
                {"role": "labeler", "id": "labeler-oracle", "args": ["--teacher", "oracle"]},
            ]},
            "edge": {"exec": ["ip", "netns", "exec", two_hosts["edge"]], "workdir": str(REPO),
                     "python": sys.executable, "roles": [{"role": "actor", "id": "actor-0"}]},
        },
    }
    (tmp_path / "cluster.yaml").write_text(yaml.safe_dump(cluster))
    launch = procs.command(["ip", "netns", "exec", two_hosts["hub"], sys.executable, "-m", "pbrl.cli",
                            "launch", str(tmp_path / "cluster.yaml"), "--out", str(tmp_path / "out")],
                           name="launch")
    deadline = time.monotonic() + 180
    while not ((tmp_path / "state" / "journal").exists() and _label_count(tmp_path / "state") >= 10):
        assert launch.poll() is None, procs.output(launch)[-3000:]
        assert time.monotonic() < deadline, "no labels within 180 s:\n" + procs.output(launch)[-3000:]
        time.sleep(0.5)

    ip("link", "set", two_hosts["edge_dev"], "down", ns=two_hosts["edge"])
    time.sleep(6)
    ip("link", "set", two_hosts["edge_dev"], "up", ns=two_hosts["edge"])
    link_back_ns = time.time_ns()

    assert procs.wait(launch, 300) == 0, procs.output(launch)[-4000:]
    out = procs.output(launch)
    assert f"run {run_id}: finished" in out
    with LogReader(tmp_path / "log.mcap") as log:
        chunks = list(log.messages(["traj/actor-0"]))
        hosts = {m.msg.hostname for m in log.messages(["status/*/*"])}
    assert any(m.log_time_ns > link_back_ns for m in chunks), "no chunks from the edge host after the link came back"
    assert len(chunks) >= 5000 // 64
    assert hosts  # every role reported its status through the router


def test_cluster_file_errors_name_the_problem(tmp_path):
    def load(doc):
        path = tmp_path / "c.yaml"
        path.write_text(yaml.safe_dump(doc))
        return load_cluster(str(path))

    with pytest.raises(ConfigError, match="no hosts"):
        load({"run": "r"})
    with pytest.raises(ConfigError, match="role 'learnr' is not one of"):
        load({"hosts": {"a": {"roles": [{"role": "learnr"}]}}})
    with pytest.raises(ConfigError, match="actor-0 appear twice"):
        load({"hosts": {"a": {"roles": ["learner", {"role": "actor", "id": "actor-0"}]},
                        "b": {"roles": [{"role": "actor", "id": "actor-0"}]}}})
    with pytest.raises(ConfigError, match="no role ends the run"):
        load({"hosts": {"a": {"roles": ["router", "actor"]}}})
    with pytest.raises(ConfigError, match="ssh or exec, not both"):
        load({"hosts": {"a": {"ssh": "u@h", "exec": ["x"], "roles": ["learner"]}}})
    with pytest.raises(ConfigError, match="not a TLS endpoint.*insecure: true"):
        load({"connect": "tcp/10.0.0.1:7447", "hosts": {"a": {"roles": ["learner"]}}})
    _, plain = load({"connect": "tcp/10.0.0.1:7447", "insecure": True, "hosts": {"a": {"roles": ["learner"]}}})
    assert "--certs" not in plain[0].argv
    _, kids = load({"run": "r1", "connect": "tls/10.0.0.1:7447", "config": "deploy/run.yaml",
                    "hosts": {"w": {"ssh": "pbrl@10.0.0.2", "workdir": "pbrl", "roles": [
                        "learner", {"role": "recorder", "args": ["--out", "runs/{run}/x.mcap"]}]}}})
    recorder, learner = kids
    assert recorder.argv == ["record", "--run", "r1", "--connect", "tls/10.0.0.1:7447",
                             "--certs", "runs/r1/certs",
                             "--run-config", "deploy/run.yaml", "--out", "runs/r1/x.mcap"]
    assert learner.final and learner.command("r1")[:8] == [*SSH, "pbrl@10.0.0.2"]
    assert "cd pbrl && exec env" in learner.command("r1")[-1]


def test_example_cluster_files_load():
    for name in ("cluster-1host.yaml", "cluster-3hosts.yaml"):
        _, kids = load_cluster(str(REPO / "deploy" / name))
        assert {k.role for k in kids} >= {"router", "recorder", "reward-service", "learner", "labeler", "actor"}
