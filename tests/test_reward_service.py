"""The reward service as a real process over a real zenoh router: leases, acks, restarts, serving."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from pbrl.bus import schema as S
from pbrl.bus.session import Bus
from pbrl.config import BusConfig
from pbrl.bus.loadgen import make_chunk
from pbrl.nets.reward import RewardEnsemble

torch.set_num_threads(1)

OBS, ACT, T, EPISODE = 4, 2, 64, 128
W = np.array([1.0, -0.5, 0.25, 0.0], np.float32)  # the known reward: r(s) = W·s


def true_reward(obs: np.ndarray) -> np.ndarray:
    return obs.reshape(len(obs), -1) @ W


def episode_chunks(rng: np.random.Generator, episode: int) -> list[S.TrajectoryChunk]:
    """One 128-step episode as two chunks, env_reward the known reward, ending terminated."""
    out = []
    for first in range(0, EPISODE, T):
        c = make_chunk(T, rng, obs_dim=OBS, act_dim=ACT, nq=3, nv=3, episode=episode, first_step=first)
        c.env_id = "Linear-v0"
        S.pack(true_reward(S.unpack(c.obs)).astype(np.float32), c.env_reward)
        done = np.zeros(T, bool)
        done[-1] = first + T == EPISODE
        S.pack(done, c.terminated)
        out.append(c)
    return out


SMALL = ["segment_length=32", "hidden_sizes=[32,32]", "epochs=30", "lr=0.01", "heldout_fraction=0.2",
         "metrics_interval_s=0.5"]


def start_service(procs, router, run_id, state_dir, *settings, name="reward"):
    sets = [a for s in (*SMALL, *settings) for a in ("--set", s)]
    proc = procs.pbrl("reward-service", "--run", run_id, "--connect", router, "--state-dir", str(state_dir),
                      *sets, name=name)
    deadline = time.monotonic() + 60
    while "ready" not in procs.output(proc):
        assert proc.poll() is None, procs.output(proc)
        assert time.monotonic() < deadline, "reward service did not start:\n" + procs.output(proc)
        time.sleep(0.05)
    return proc


class Client:
    """The test's own bus member: feeds chunks, pulls queries and labels them as the oracle."""

    def __init__(self, router, run_id, labeler="lab"):
        self.bus = Bus(BusConfig(connect=[router]), run_id, role="labeler", process_id=labeler)
        self.labeler = labeler
        self.acks = self.bus.subscribe(self.bus.topics.acks(labeler), S.LabelAck)
        self.labels = self.bus.publisher(self.bus.topics.labels(labeler))
        self.traj = self.bus.publisher(self.bus.topics.traj("actor-0"))
        self.rng = np.random.default_rng(0)
        self.episodes = 0
        time.sleep(0.3)  # our subscription reaches the router

    def feed(self, episodes: int) -> None:
        for _ in range(episodes):
            for c in episode_chunks(self.rng, self.episodes):
                self.traj.put(c)
            self.episodes += 1

    def pull(self, lease_s=30.0, timeout=2.0) -> S.PreferenceQuery | None:
        got = self.bus.query(self.bus.topics.queries_next(self.labeler), S.PreferenceQuery,
                             parameters=f"lease_s={lease_s}", timeout=timeout)
        assert len(got) <= 1
        return got[0].msg if got else None

    def pull_wait(self, lease_s=30.0, within=30.0) -> S.PreferenceQuery:
        deadline = time.monotonic() + within
        while (q := self.pull(lease_s)) is None:
            assert time.monotonic() < deadline, "no query was handed out"
            time.sleep(0.05)
        return q

    def answer(self, query_id: str, choice=None, query=None) -> S.LabelAck:
        if choice is None:
            left = S.unpack(query.left.env_reward).sum()
            right = S.unpack(query.right.env_reward).sum()
            choice = S.Choice.LEFT if left > right else S.Choice.RIGHT
        self.labels.put(S.Label(query_id=query_id, labeler_id=self.labeler, choice=choice, teacher="oracle"))
        got = self.acks.get(timeout=10)
        assert got is not None, "no ack"
        assert got.msg.query_id == query_id
        return got.msg

    def watch_service(self):
        return self.bus.subscribe(self.bus.topics.status("reward-service", "*"), S.ProcessStatus)

    @staticmethod
    def wait_running(statuses, within: float = 30.0) -> None:
        """Until a service reports RUNNING, which it does once its subscriptions are declared: a
        label published after that reaches it (declarations and data come in order)."""
        got = statuses.get(timeout=within)
        while got is not None and got.msg.state != S.ProcessStatus.RUNNING:
            got = statuses.get(timeout=within)
        assert got is not None, "the restarted reward service never reported RUNNING"

    def close(self):
        self.bus.close()


@pytest.fixture
def client(router, run_id):
    c = Client(router, run_id)
    yield c
    c.close()


@pytest.mark.timeout(90)
@pytest.mark.parametrize("name", ["kcenter", "near_on_policy"])
def test_kcenter_and_near_on_policy_choose_the_queries_before_and_after_a_model(procs, router, run_id, tmp_path,
                                                                                client, name):
    start_service(procs, router, run_id, tmp_path / "state", "acquisition_size=2", f"acquisition={name}")
    client.feed(4)
    versions = []
    for _ in range(6):
        q = client.pull_wait()
        assert q.acquisition == name
        versions.append(q.model_version)
        assert client.answer(q.query_id, query=q).accepted
    assert versions[0] == 0 and versions[-1] >= 1, versions


@pytest.mark.timeout(90)
def test_a_dying_labeler_loses_no_query_and_labels_are_accepted_once(procs, router, run_id, tmp_path, client):
    start_service(procs, router, run_id, tmp_path / "state", "acquisition_size=1", "acquisition=bald")
    client.feed(3)
    dying = procs.start("tests/procs/reward_labeler.py", "--run", run_id, "--connect", router,
                        "--id", "lab-dies", "--lease-s", "2", name="dying")
    deadline = time.monotonic() + 30
    while not procs.output(dying).strip():
        assert dying.poll() is None and time.monotonic() < deadline, procs.output(dying)
        time.sleep(0.05)
    held = json.loads(procs.output(dying).splitlines()[0])
    procs.stop(dying, signal.SIGKILL)

    # the only query is leased to the dead labeler: nobody else gets it until the lease runs out
    assert client.pull() is None
    while time.time_ns() < held["lease_expires_ns"]:
        time.sleep(0.05)
    back = client.pull_wait()
    assert back.query_id == held["query_id"] and back.lease_expires_ns > held["lease_expires_ns"]
    assert S.unpack(back.left.obs).shape == (32, OBS) and S.unpack(back.right.qpos).shape == (32, 3)
    assert back.left.episode_id != back.right.episode_id or back.left.start_step != back.right.start_step

    ack = client.answer(back.query_id, query=back)
    assert ack.accepted and ack.reason == "" and ack.labels_total == 1
    again = client.answer(back.query_id, query=back)
    assert not again.accepted and again.reason.startswith("duplicate") and again.labels_total == 1
    unknown = client.answer("q-nope", S.Choice.LEFT)
    assert not unknown.accepted and "unknown query id" in unknown.reason and unknown.labels_total == 1


@pytest.mark.timeout(120)
def test_kill_9_and_restart_keeps_every_acknowledged_label(procs, router, run_id, tmp_path, client):
    state = tmp_path / "state"
    service = start_service(procs, router, run_id, state, "acquisition_size=4", "refit_between_acquisitions=false")
    client.feed(3)
    acked = []
    for choice in (S.Choice.LEFT, S.Choice.EQUAL, S.Choice.SKIP):
        q = client.pull_wait()
        ack = client.answer(q.query_id, choice)
        assert ack.accepted, ack.reason
        acked.append(q.query_id)
    held = client.pull_wait()  # leased, not answered yet
    procs.stop(service, signal.SIGKILL)

    statuses = client.watch_service()
    time.sleep(0.3)  # the subscription reaches the router
    start_service(procs, router, run_id, state, "acquisition_size=4", "refit_between_acquisitions=false",
                  name="reward-again")
    client.wait_running(statuses)
    for qid in acked:
        ack = client.answer(qid, S.Choice.RIGHT)
        assert not ack.accepted and ack.reason.startswith("duplicate"), ack.reason
        assert ack.labels_total == 3
    ack = client.answer(held.query_id, S.Choice.RIGHT)  # the lease survived the restart too
    assert ack.accepted and ack.labels_total == 4, ack.reason
    later = client.pull_wait()
    assert later.query_id not in acked + [held.query_id]


@pytest.mark.timeout(150)
def test_end_to_end_trains_on_labels_publishes_versions_and_serves_predictions(procs, router, run_id, tmp_path, client):
    bus = client.bus
    models = bus.subscribe(bus.topics.reward_model, S.RewardModelSnapshot)
    metrics = bus.subscribe(bus.topics.metrics("reward-service"), S.Metrics, ring=True, capacity=4)
    start_service(procs, router, run_id, tmp_path / "state", "acquisition_size=5")
    obs = np.random.default_rng(7).standard_normal((500, OBS)).astype(np.float32)
    act = np.zeros((500, ACT), np.float32)
    request = S.RewardPredictRequest()
    S.pack(obs, request.obs)
    S.pack(act, request.action)

    [reply] = [r.msg for r in bus.query(bus.topics.reward_predict, S.RewardPredictReply, request)]
    assert "no reward model yet" in reply.error
    assert bus.query(bus.topics.reward_latest, S.RewardModelSnapshot, timeout=1) == []

    client.feed(20)
    for _ in range(40):
        q = client.pull_wait()
        assert client.answer(q.query_id, query=q).accepted
    versions = []
    deadline = time.monotonic() + 60
    while not versions or versions[-1].num_labels < 40:
        assert time.monotonic() < deadline, f"no model trained on 40 labels; versions {[(v.version, v.num_labels) for v in versions]}"
        got = models.get(timeout=1)
        if got is not None:
            versions.append(got.msg)
    assert [v.version for v in versions] == list(range(1, len(versions) + 1)) and len(versions) >= 2
    # the queries chosen after the first model came from its disagreement, not at random
    assert client.pull_wait().acquisition == "disagreement"

    [reply] = [r.msg for r in bus.query(bus.topics.reward_predict, S.RewardPredictReply, request)]
    assert reply.error == "" and reply.model_version == versions[-1].version
    members, mean, std = (S.unpack(getattr(reply, f)) for f in ("member_reward", "mean", "std"))
    assert members.shape == (3, 500) and mean.shape == std.shape == (500,)
    assert np.corrcoef(mean, true_reward(obs))[0, 1] > 0.8
    local = RewardEnsemble.from_snapshot(versions[-1]).predict(obs, act)
    np.testing.assert_allclose(members, local[0].numpy(), rtol=1e-4, atol=1e-5)
    [latest] = bus.query(bus.topics.reward_latest, S.RewardModelSnapshot)
    assert latest.msg.version == versions[-1].version

    bad = S.RewardPredictRequest()
    S.pack(obs[:, :3], bad.obs)
    S.pack(act, bad.action)
    [reply] = [r.msg for r in bus.query(bus.topics.reward_predict, S.RewardPredictReply, bad)]
    assert "observation size 3" in reply.error and "obs_dim 4" in reply.error

    deadline = time.monotonic() + 10
    while True:
        got = metrics.get(timeout=1)
        if got is not None and got.msg.values["model_version"] == versions[-1].version:
            break
        assert time.monotonic() < deadline, "no metrics of the last model"
    v = got.msg.values
    assert v["labels"] == 40 and v["heldout_accuracy"] == pytest.approx(versions[-1].heldout_accuracy, nan_ok=True)
    assert v["env_reward_agreement"] > 0.8 and v["pool_segments"] == 80 and v["env_steps"] == 20 * EPISODE


@pytest.mark.timeout(60)
def test_an_unknown_setting_stops_the_service_with_its_name(procs, run_id, tmp_path):
    proc = procs.pbrl("reward-service", "--run", run_id, "--state-dir", str(tmp_path), "--set", "ensemble=5")
    assert procs.wait(proc, 45) == 2
    assert "unknown key(s) ensemble in reward_service" in procs.output(proc)


@pytest.mark.timeout(300)
def test_the_benchmark_runs_at_its_quick_size_and_writes_its_figures(tmp_path):
    from conftest import REPO

    out = tmp_path / "bench.json"
    done = subprocess.run([sys.executable, "bench/reward_service.py", "--quick", "--device", "cpu", "--json", str(out)],
                          cwd=REPO, capture_output=True, text=True, timeout=280)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    figures = json.loads(out.read_text())
    assert figures["device"] == "cpu" and figures["quick"] is True
    for key in ("predict_median_ms", "predict_bare_forward_median_ms", "predict_vs_bare", "acquisition_bald_cold_ms",
                "train_update_s"):
        assert figures[key] > 0, key
        assert key in done.stdout
