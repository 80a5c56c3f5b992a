"""Scripted labeler processes against a real query server (tests/procs/query_server.py)."""

from __future__ import annotations

import signal
import time

import numpy as np
import pytest

from pbrl.bus import schema as S
from pbrl.bus.session import Bus
from pbrl.config import BusConfig
from pbrl.log.reader import LogReader

from procs.query_server import make_queries

ENV, HORIZON = "HalfCheetah-v5", 25


def wait_output(procs, proc, text: str, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while text not in procs.output(proc):
        assert proc.poll() is None, f"{proc.args} exited:\n{procs.output(proc)[-3000:]}"
        assert time.monotonic() < deadline, f"no {text!r} from {proc.args}:\n{procs.output(proc)[-3000:]}"
        time.sleep(0.05)


def wait_member(bus: Bus, role: str, count: int = 1, timeout: float = 20) -> None:
    deadline = time.monotonic() + timeout
    while len(bus.members(role)) < count:
        assert time.monotonic() < deadline, f"fewer than {count} {role} processes came up"
        time.sleep(0.05)


def collect(sub, count: int, timeout: float) -> list:
    out, deadline = [], time.monotonic() + timeout
    while len(out) < count and time.monotonic() < deadline:
        got = sub.get(timeout=0.2)
        if got is not None:
            out.append(got.msg)
    return out


def start_server(procs, router, run_id, queries: int, *extra: str):
    server = procs.start("tests/procs/query_server.py", "--run", run_id, "--connect", router,
                         "--env", ENV, "--queries", str(queries), "--horizon", str(HORIZON),
                         "--budget", "100", *extra, name="query_server")
    wait_output(procs, server, "ready", 60)
    return server


@pytest.mark.timeout(90)
def test_oracle_labeler_labels_every_query_once(procs, router, run_id):
    n = 10
    with Bus(BusConfig(connect=[router]), run_id, role="tester", process_id="tester") as bus:
        labels = bus.subscribe(bus.topics.labels_all, S.Label)
        acks = bus.subscribe(bus.topics.key("acks/*"), S.LabelAck)
        start_server(procs, router, run_id, n)
        labeler = procs.pbrl("labeler", "--run", run_id, "--connect", router, "--teacher", "oracle",
                             "--max-labels", str(n), name="labeler")
        assert procs.wait(labeler, 60) == 0, procs.output(labeler)
        got = collect(labels, n, 10)
        got_acks = collect(acks, n, 10)
        assert collect(labels, 1, 1.0) == []  # nothing more: every query labeled once

    truth = {q.query_id: q for q in make_queries(ENV, n, HORIZON, seed=0)}
    assert sorted(label.query_id for label in got) == sorted(truth)
    for label in got:
        assert (label.labeler_id, label.teacher, label.model_version) == ("labeler-oracle", "oracle", 7)
        assert 0 <= label.response_time_s < 5
        assert label.header.source_id == "labeler-oracle"
        q = truth[label.query_id]
        r0 = S.unpack(q.left.env_reward).sum()
        r1 = S.unpack(q.right.env_reward).sum()
        assert label.choice == (S.Choice.LEFT if r0 > r1 else S.Choice.RIGHT), label.query_id
    assert len(got_acks) == n and all(a.accepted for a in got_acks), [a.reason for a in got_acks]
    assert max(a.labels_total for a in got_acks) == n
    assert {a.budget_total for a in got_acks} == {100}
    assert "sent 10, accepted 10, refused 0, unacked 0" in procs.output(labeler)


@pytest.mark.timeout(120)
def test_mixed_labelers_are_accepted_and_recorded_with_their_source(procs, router, run_id, tmp_path):
    """An oracle and a skip teacher label one queue at once; the log holds each label's source."""
    n = 16
    out = tmp_path / "run.mcap"
    recorder = procs.pbrl("record", "--run", run_id, "--out", str(out), "--connect", router,
                          name="recorder")
    with Bus(BusConfig(connect=[router]), run_id, role="tester", process_id="tester") as bus:
        wait_member(bus, "recorder")
        acks = bus.subscribe(bus.topics.key("acks/*"), S.LabelAck)
        # the server answers no pull until both labelers are pulling at once, so the one that
        # starts first cannot take every query before the other has asked for one
        server = start_server(procs, router, run_id, n, "--wait-for-labelers", "2")
        # a threshold near the median segment return, so that the skip teacher declines some
        returns = [S.unpack(seg.env_reward).sum() for q in make_queries(ENV, n, HORIZON, seed=0)
                   for seg in (q.left, q.right)]
        threshold = float(np.median(returns))
        labelers = [
            procs.pbrl("labeler", "--run", run_id, "--connect", router, "--teacher", "oracle",
                       "--id", "oracle-a", name="oracle"),
            procs.pbrl("labeler", "--run", run_id, "--connect", router, "--teacher", "skip",
                       "--set", f"skip_threshold={threshold}", name="skip"),
        ]
        wait_output(procs, server, "open: labeler-skip, oracle-a pulling", 60)
        wait_output(procs, server, "all answered", 60)
        got_acks = collect(acks, n, 10)
        for p in labelers:
            procs.stop(p)
            assert p.returncode == 0, procs.output(p)
    procs.stop(recorder, signal.SIGINT)
    assert recorder.returncode == 0, procs.output(recorder)

    assert len(got_acks) == n and all(a.accepted for a in got_acks), [a.reason for a in got_acks]
    with LogReader(out) as log:
        logged = [m.msg for m in log.messages(topics=["labels/*"])]
    assert sorted(m.query_id for m in logged) == [f"q-{i:04d}" for i in range(n)]
    sources = {(m.labeler_id, m.teacher) for m in logged}
    assert sources == {("oracle-a", "oracle"), ("labeler-skip", "skip")}, sources
    for m in logged:
        assert m.header.source_id == m.labeler_id
        if m.teacher == "oracle":
            assert m.choice in (S.Choice.LEFT, S.Choice.RIGHT)
    skipped = [m for m in logged if m.choice == S.Choice.SKIP]
    assert all(m.teacher == "skip" for m in skipped)
    # a decline is an answer (counted, not trained on), as in the reward service: each accepted
    # answer, skip or not, counts one more
    assert sorted(a.labels_total for a in got_acks) == list(range(1, n + 1))


def test_bad_command_line_is_a_clear_error(capsys):
    from pbrl.cli import main

    assert main(["labeler", "--run", "r", "--teacher", "equal"]) == 2
    assert "equal_threshold must be set > 0" in capsys.readouterr().err
    assert main(["labeler", "--run", "r", "--id", "a/b"]) == 2
    assert "labeler id (--id) 'a/b' must be non-empty" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["labeler", "--run", "r", "--teacher", "grumpy"])
    assert "invalid choice: 'grumpy'" in capsys.readouterr().err
    # a role keeps Python's SIGPIPE handling: with the default action a TCP peer's reset kills it
    import signal

    assert signal.getsignal(signal.SIGPIPE) == signal.SIG_IGN


@pytest.mark.timeout(60)
def test_a_query_desk_serves_only_its_own_labeler_ids_and_hears_only_their_acks(router, run_id):
    from labeler.queries import QueryDesk

    query = make_queries(ENV, 1, 2, 0)[0]
    with Bus(BusConfig(connect=[router]), run_id, role="labeler", process_id="lab") as mine, \
            Bus(BusConfig(connect=[router]), run_id, role="reward-service", process_id="svc") as service:
        desk = QueryDesk(mine)
        try:
            for foreign in ("labx", "other", "other.lab", "lab.", "x.lab"):
                with pytest.raises(ValueError, match=f"labeler id '{foreign}' is not this process's"):
                    desk.pull(foreign, 30)
                with pytest.raises(ValueError, match="is not this process's"):
                    desk.answer(foreign, "oracle", query, S.Choice.LEFT, 0.1)
            with pytest.raises(ValueError, match="must be non-empty"):
                desk.pull("lab/../x", 30)
            labels = service.subscribe(service.topics.labels_all, S.Label)
            pubs = {lid: service.publisher(service.topics.acks(lid))
                    for lid in ("lab", "lab.alice", "labx", "other")}
            time.sleep(0.5)   # the subscriptions reach the router
            for lid in ("lab", "lab.alice"):
                desk.answer(lid, "oracle", query, S.Choice.LEFT, 0.1)
                got = labels.get(timeout=5)
                assert got.key == service.topics.labels(lid) and got.msg.header.source_id == "lab"
                pubs[lid].put(S.LabelAck(query_id=query.query_id, labeler_id=lid, accepted=True,
                                         labels_total=len(lid)))
                ack = desk.wait_ack(lid, query.query_id, timeout=5)
                assert ack is not None and ack.labels_total == len(lid), lid
            # acks of another process's ids never reach this desk (its progress would show them)
            for lid in ("labx", "other"):
                pubs[lid].put(S.LabelAck(query_id=query.query_id, labeler_id=lid, labels_total=99))
            time.sleep(0.5)
            assert desk.progress.labels_total == len("lab.alice")
        finally:
            desk.close()
