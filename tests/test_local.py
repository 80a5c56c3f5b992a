"""`pbrl local`: a whole run as real processes on loopback, supervised, recorded, restartable."""

from __future__ import annotations

import json
import os
import re
import signal
from pathlib import Path

import pytest
import yaml

from conftest import TINY, accepted_labels, child_pid, random_return, tensorboard_scalars, wait_for
from pbrl.bus import schema as S
from pbrl.log.reader import LogReader
from pbrl.nets.policy import from_message


def local(procs, tmp_path, run, *args):
    return procs.pbrl("local", "--runs-dir", str(tmp_path / "runs"), "--run", run, *TINY, *args,
                      name=f"local-{run}")


def log_messages(path: Path, pattern: str) -> list:
    with LogReader(path) as log:
        return [m for m in log.messages([pattern])]


def labeler_acked(run_dir: Path) -> set[str]:
    """The query ids whose label an acknowledgement confirmed, from the labelers' own records."""
    return {json.loads(line)["query_id"] for path in (run_dir / "labels").glob("*.acks.jsonl")
            for line in path.read_text().splitlines()}


def message_keys(path: Path) -> set[tuple]:
    with LogReader(path) as log:
        return {(m.topic, m.msg.header.source_id, m.msg.header.incarnation, m.msg.header.seq)
                for m in log.messages() if m.msg is not None}


@pytest.mark.timeout(660)
def test_local_run_finishes_records_everything_and_beats_random(tiny_run):
    run_dir = tiny_run
    out = (run_dir / "stdout.txt").read_text()
    assert "run tiny: finished" in out, out[-3000:]
    assert f"run folder: {run_dir}" in out
    # local.secure: every flow below went through the router's access control
    assert "access control: 7 identities" in (run_dir / "logs" / "router.log").read_text()
    random_line = re.search(r"for reference, Pendulum-v1 at 7,000 env steps: random policy (-[\d,.]+)", out)
    assert random_line, out[-2000:]
    # the evaluator measured it on its evaluation episodes: the same figure as the test's own
    assert abs(float(random_line.group(1).replace(",", "")) - random_return("Pendulum-v1")) < 1.0

    log_path = run_dir / "log.mcap"
    with LogReader(log_path) as log:
        summary = log.summary()
    counts = {t.topic.split("/", 2)[2]: t.count for t in summary.topics}   # pbrl/<run>/<key>
    config = summary.config
    assert counts.get("traj/actor-0", 0) >= 7000 // 64, counts
    assert counts.get("queries/issued", 0) >= 100, counts
    assert counts.get("labels/labeler-oracle", 0) >= 100, counts
    assert counts.get("acks/labeler-oracle", 0) >= 100, counts
    assert counts.get("policy/weights", 0) >= 5, counts
    assert counts.get("reward/model", 0) >= 3, counts

    # the resolved config is in the run folder and in the log
    saved = yaml.safe_load((run_dir / "config.yaml").read_text())
    assert saved["learner"]["env"] == "Pendulum-v1" and saved["reward_service"]["budget_total"] == 100
    assert saved["reward_service"]["heldout_fraction"] == 0.25
    assert saved["learner"]["sac"]["hidden"] == [128, 128]
    assert config["reward_service"]["budget_total"] == 100 and config["local"]["run"] == "tiny"

    # PEBBLE's preset: 700 env steps (a tenth of the run) of pre-training after the 1,000 random
    # steps, no query before they are done, the critics reset when the learned reward takes over
    assert saved["local"]["method"] == "pebble" and saved["learner"]["sac"]["unsup_steps"] == 700
    assert saved["reward_service"]["first_round_steps"] == 1700
    service = [m.msg.values for m in log_messages(log_path, "metrics/reward-service")]
    assert service and all(v["env_steps"] >= 1700 for v in service if v["queries_issued"] > 0)
    learner = [m.msg.values for m in log_messages(log_path, "metrics/learner")]
    active = [v["updates"] for v in learner if v.get("unsup/active") == 1.0]
    after = [v["updates"] for v in learner if v.get("unsup/active") == 0.0]
    assert active and after and max(active) <= min(after) and min(after) >= 700, (active[-3:], after[:3])
    assert "critics reinitialised" in (run_dir / "logs" / "learner.log").read_text()

    # final weights load, TensorBoard events were written
    weights = S.decode((run_dir / "policy_final.pb").read_bytes(), S.PolicyWeights)
    from_message(weights)
    scalars = tensorboard_scalars(run_dir / "tensorboard")
    for tag in ("evaluator/eval_return", "evaluator/eval_predicted_return", "learner/train_return",
                "learner/loss/critic", "learner/updates_per_s", "reward-service/heldout_accuracy",
                "reward-service/env_reward_agreement", "reward-service/labels", "reward-service/train_loss"):
        assert scalars.get(tag), f"no TensorBoard scalar {tag}: {sorted(scalars)}"
    assert max(v for _, v in scalars["reward-service/labels"]) == 100

    # learned from preferences: the last evaluation (the evaluator's, of the learner's final
    # policy; the learner's loop evaluates nothing) on the true reward beats a random policy
    assert not any("eval_return" in v for v in learner)
    final = [m.msg for m in log_messages(log_path, "metrics/evaluator") if "eval_return" in m.msg.values][-1]
    assert final.values["eval_env_steps"] >= 7000
    baseline = random_return("Pendulum-v1")
    assert final.values["eval_return"] > baseline + 300, (final.values["eval_return"], baseline)
    assert final.values["reward_model_version"] >= 3


def test_the_summary_reads_the_measured_references_and_says_what_the_labels_bought():
    from deploy.local import REFERENCES, references

    measured = yaml.safe_load(REFERENCES.read_text())["Pendulum-v1"][10000]
    zero, true = measured["zero_label"], measured["true_reward"]
    lines = references("Pendulum-v1", 10000, "model", final=zero + 0.75 * (true - zero), random=-1234.5)
    assert lines[0] == "random policy -1,234.5"
    assert f"zero-label control {zero:,.1f}" in lines[1] and f"{true:,.1f}" in lines[1]
    assert lines[2] == "this run got 0.75 of the way from the zero-label control to the true reward"
    assert references("Pendulum-v1", 1234, "model", final=0.0, random=-1.0) == ["random policy -1.0"]


@pytest.mark.timeout(540)
def test_killed_roles_are_restarted_and_the_log_keeps_every_acked_label(procs, tmp_path):
    """SIGKILL of the actor, the reward service and then the recorder mid-run: each is restarted,
    and the finished log (all its segments) holds every label whose ack the labeler received (its
    own record, not the log) and every message the killed recorder had written."""
    from pbrl.log.reader import recover

    run = "kills"
    run_dir = tmp_path / "runs" / run
    p = local(procs, tmp_path, run, "--steps", "6000", "--budget", "100")
    actor_pid = wait_for(lambda: child_pid(run, "actor-0"), 60, "actor-0 to start")
    wait_for(lambda: accepted_labels(run_dir) >= 10, 150, "the first labels")
    os.kill(actor_pid, signal.SIGKILL)
    wait_for(lambda: (child_pid(run, "actor-0") or actor_pid) != actor_pid, 60, "actor-0 to be restarted")
    before = accepted_labels(run_dir)
    service_pid = child_pid(run, "reward-service")
    os.kill(service_pid, signal.SIGKILL)
    wait_for(lambda: (child_pid(run, "reward-service") or service_pid) != service_pid, 60,
             "the reward service to be restarted")
    wait_for(lambda: accepted_labels(run_dir) > before, 150, "labels after the restart")
    recorder_pid = child_pid(run, "recorder")
    os.kill(recorder_pid, signal.SIGKILL)
    killed = tmp_path / "killed.mcap"   # copied before the restarted recorder can touch it
    killed.write_bytes((run_dir / "log.mcap").read_bytes())
    wait_for(lambda: (child_pid(run, "recorder") or recorder_pid) != recorder_pid, 60,
             "the recorder to be restarted")

    assert procs.wait(p, 400) == 0, procs.output(p)[-4000:]
    out = procs.output(p)
    for role in ("actor-0", "reward-service", "recorder"):
        assert re.search(rf"{role} exited with status -9; restart 1/", out), out[-3000:]

    acked = labeler_acked(run_dir)
    labels = {m.msg.query_id for m in log_messages(run_dir, "labels/*")}
    assert len(acked) > before
    missing = sorted(acked - labels)
    assert not missing, f"{len(missing)} of {len(acked)} acked labels missing from the log: {missing[:10]}"
    # every label the service made durable (acked or not yet) is in the log too
    assert accepted_labels(run_dir) <= len(labels)
    assert (run_dir / "log.mcap.unfinished").read_bytes() == killed.read_bytes()
    recover(killed, tmp_path / "first-recorder.mcap")
    lost = message_keys(tmp_path / "first-recorder.mcap") - message_keys(run_dir)
    assert not lost, f"{len(lost)} messages the first recorder had written are gone: {sorted(lost)[:5]}"
    with LogReader(run_dir) as log:
        assert len(log.segments) == 2
    print(f"\nacked labels missing from the log: 0 of {len(acked)}; messages of the killed "
          f"segment missing: 0 of {len(message_keys(tmp_path / 'first-recorder.mcap'))}")
    # the restarted actor rejoined: chunks from two incarnations of actor-0
    incarnations = {m.msg.header.incarnation for m in log_messages(run_dir, "traj/actor-0")}
    assert len(incarnations) == 2


def test_every_method_trains_a_policy_learner_and_an_unknown_algo_is_refused_by_name():
    from deploy.local import LocalConfig
    from deploy.methods import METHODS, algo_of, methods_training
    from pbrl.algorithms import POLICY_LEARNERS, discrete_learners
    from pbrl.config import ConfigError

    assert all(algo_of(m) in POLICY_LEARNERS for m in METHODS)
    assert methods_training(discrete_learners()) == ["prefppo"]
    assert LocalConfig(method="prefppo").algo == "ppo"
    with pytest.raises(ConfigError, match="local.algo 'dqn' must be sac or ppo"):
        LocalConfig(algo="dqn")


def test_local_refuses_bad_settings_by_name(procs, tmp_path):
    runs = tmp_path / "runs"
    p = procs.pbrl("local", "--runs-dir", str(runs), "--set", "learner.sac.bogus=1", name="bad1")
    assert procs.wait(p, 60) == 2
    assert "unknown key(s) bogus in learner.sac" in procs.output(p)
    p = procs.pbrl("local", "--runs-dir", str(runs), "--budget", "0", name="bad2")
    assert procs.wait(p, 60) == 2
    assert "needs labels" in procs.output(p)
    assert not runs.exists(), "nothing is created for a refused config"


def test_a_killed_supervisor_takes_its_roles_with_it_and_the_log_is_finished(procs, tmp_path):
    """SIGKILL of `pbrl local` itself: its roles (in sessions of their own, out of reach of a
    terminal's Ctrl-C) get SIGTERM from the kernel and stop; the recorder finishes the log."""
    run = "orphans"
    p = local(procs, tmp_path, run, "--reward", "env", "--steps", "100000")
    roles = ["actor-0", "learner", "recorder"]
    pids = {r: wait_for(lambda r=r: child_pid(run, r), 60, f"{r} to start") for r in roles}
    wait_for(lambda: (tmp_path / "runs" / run / "log.mcap").exists(), 60, "the log")
    p.kill()
    p.wait(10)
    def running(pid: int) -> bool:
        try:
            return b"zombie" not in Path(f"/proc/{pid}/status").read_bytes().lower()
        except OSError:
            return False

    wait_for(lambda: not any(running(pid) for pid in pids.values()), 60, "the roles to stop")
    with LogReader(tmp_path / "runs" / run / "log.mcap") as log:   # finished and indexed
        assert log.summary() is not None
