"""A stranger on the run's router sends bad input on every topic and queryable of a live
`pbrl local` run: no role stops, the run goes on, and the refusals are counted in the metrics."""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

import fuzz_cases as F
from conftest import TINY, accepted_labels, child_pid, wait_for
from pbrl.bus import schema as S
from pbrl.bus.session import Bus
from pbrl.config import BusConfig

ROLES = {"recorder": "recorder", "reward-service": "reward-service", "learner": "learner",
         "evaluator": "evaluator", "labeler-oracle": "labeler", "actor-0": "actor"}


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"


@pytest.mark.timeout(600)
def test_bad_messages_on_every_topic_stop_no_role(procs, tmp_path):
    run = "fuzz"
    run_dir = tmp_path / "runs" / run
    p = procs.pbrl("local", "--runs-dir", str(tmp_path / "runs"), "--run", run, *TINY,
                   "--steps", "8000", "--budget", "100", name="local-fuzz")
    wait_for(lambda: accepted_labels(run_dir) >= 10, 240, "the first labels")
    pids = {name: wait_for(lambda n=name: child_pid(run, n), 30, f"{name} to run") for name in ROLES}
    endpoint = yaml.safe_load((run_dir / "config.yaml").read_text())["connect"][0]

    rng = np.random.default_rng(11)
    topics, queries = F.topic_cases(rng), F.query_cases(rng)
    tried = {key: len(v) for key, v in topics.items()}
    with Bus(BusConfig(connect=[endpoint]), run, "stranger", "stranger") as bus:
        metrics = bus.subscribe(bus.topics.metrics("*"), S.Metrics, capacity=4096)
        latest: dict[str, dict] = {}

        def learner_steps() -> float:
            for got in metrics.drain():
                latest[got.msg.header.source_id] = dict(got.msg.values)
            return latest.get("learner", {}).get("env_steps", 0)

        steps_before = wait_for(learner_steps, 30, "the learner's metrics")
        for key, payloads in topics.items():
            pub = bus.publisher(bus.topics.key(key))
            for payload in payloads:
                pub.put_raw(payload)
                time.sleep(0.01)
        replies = {}
        for key, params, payload in queries:
            selector = bus.topics.key(key) + (f"?{params}" if params else "")
            got = list(bus.session.get(selector, payload=payload, timeout=5.0))
            kind = "queries/next" if key.startswith("queries/") else key   # its labeler id folded
            replies[(kind, key[:40], params[:30], len(payload or b""))] = got
            tried[kind] = tried.get(kind, 0) + 1
        # the predict queryable answered each bad request with an error, not silence
        predict = [r for (k, _, _, _), rs in replies.items() if k == "reward/predict" for r in rs]
        assert len(predict) >= 6
        # and the lease queryable each bad pull (all but the last, a half-second lease, are bad)
        pulls = [r for (k, _, _, _), rs in replies.items() if k == "queries/next" for r in rs]
        assert sum(r.err is not None for r in pulls) >= 10, [(r.err or r.ok) for r in pulls]

        # afterwards: every role still runs as its first process, and the run goes on
        labels_after_fuzz = accepted_labels(run_dir)

        def progressed():
            return learner_steps() >= steps_before + 1000 and accepted_labels(run_dir) > labels_after_fuzz

        wait_for(progressed, 240, "env steps and acknowledged labels to keep increasing")
        for name, pid in pids.items():
            assert alive(pid), f"{name} (pid {pid}) died"
            assert child_pid(run, name) == pid, f"{name} was restarted"
        members = {key.rsplit("/", 2)[-1] for key in bus.members()}
        assert set(ROLES) <= members, members
        assert p.poll() is None, "the supervising pbrl local process died"

        # the refusals are counted in the roles' metrics, by topic and reason
        time.sleep(3)
        learner_steps()
        refused = {src: {k: v for k, v in vals.items() if k.startswith("refused/")}
                   for src, vals in latest.items()}
        assert any(k.startswith("refused/traj/") for k in refused["learner"]), refused["learner"]
        assert any(k.startswith("refused/reward/model/") for k in refused["learner"]), refused["learner"]
        assert any(k.startswith("refused/policy/weights/") for k in refused["actor-0"]), refused["actor-0"]
        assert any(k.startswith("refused/policy/weights/") for k in refused["evaluator"]), refused["evaluator"]
        assert any(k.startswith("refused/flow/credits/") for k in refused["actor-0"]), refused["actor-0"]
        service = refused["reward-service"]
        for prefix in ("refused/traj/", "refused/labels/", "refused/reward/predict/"):
            assert any(k.startswith(prefix) for k in service), (prefix, service)
        assert service.get("refused/labels/source", 0) >= 1, service   # the stranger's label as labeler-oracle

    assert procs.wait(p, 400) == 0, procs.output(p)[-4000:]
    out = procs.output(p)
    assert "restart" not in out, out[-3000:]
    print("\nfuzz cases tried per topic:", tried)
    print("roles lost: 0 of", len(ROLES))
