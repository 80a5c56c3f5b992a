"""Offline use of a run's log: replay onto the bus, reward refit, offline IQL, report, resume."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import (REPO, TINY, accepted_labels, child_pid, free_port, tensorboard_scalars, wait_for,
                      wait_for_port)
from pbrl.log.reader import LogReader


def pbrl(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pbrl.cli", *args], cwd=REPO, capture_output=True,
                          text=True, timeout=timeout)


@pytest.fixture
def logged_run(tiny_run) -> Path:
    """The log of a finished small Pendulum-v1 preference run (pbrl local)."""
    return tiny_run / "log.mcap"


def number(text: str) -> int:
    """An integer as the commands print it (1,234)."""
    return int(text.replace(",", ""))


def topic_counts(path: Path) -> dict[str, int]:
    with LogReader(path) as log:
        return {t.topic.split("/", 2)[2]: t.count for t in log.summary().topics}


@pytest.mark.timeout(900)
def test_replay_is_recorded_again_message_for_message(procs, tmp_path, logged_run, run_id):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    procs.pbrl("router", "--listen", endpoint, name="router")
    wait_for_port(port)
    out = tmp_path / "replayed.mcap"
    recorder = procs.pbrl("record", "--run", run_id, "--out", str(out), "--connect", endpoint, name="recorder")
    with LogReader(logged_run) as log:
        s = log.summary()
    speed = max(1.0, (s.end_ns - s.start_ns) / 1e9 / 8)    # the whole run in about 8 s
    started = time.monotonic()
    done = pbrl("replay", str(logged_run), "--speed", str(speed), "--run", run_id,
                "--connect", endpoint, "--wait-for", "recorder")
    elapsed = time.monotonic() - started
    assert done.returncode == 0, done.stderr[-3000:]
    os.killpg(recorder.pid, signal.SIGINT)
    assert procs.wait(recorder, 30) == 0

    original, replayed = topic_counts(logged_run), topic_counts(out)
    # the new recorder adds its own status and metrics; the replayer adds its status
    own = lambda t: t.startswith("status/") or t == "metrics/recorder"  # noqa: E731
    assert {t: n for t, n in original.items() if not own(t)} == \
           {t: n for t, n in replayed.items() if not own(t)}
    assert elapsed >= 0.8 * (s.end_ns - s.start_ns) / 1e9 / speed, "replay ran faster than --speed"
    with LogReader(out) as log:
        assert log.run_id == run_id
        chunk = next(log.messages(["traj/*"]))
        assert chunk.msg.header.run_id == run_id


def test_offline_refit_reaches_the_online_models_accuracy(logged_run):
    done = pbrl("offline", "reward", str(logged_run), "--out", str(logged_run.parent / "refit.pb"))
    assert done.returncode == 0, done.stderr[-3000:]
    assert re.search(r"held-out preference accuracy \(on the logged answers\): refit [\d.]+, online model [\d.]+",
                     done.stdout), done.stdout
    sizes = re.search(r"test set: ([\d,]+) logged segments no query used \(of ([\d,]+) cut from the log's "
                      r"chunks as the pool cuts them; ([\d,]+) share steps with a queried segment", done.stdout)
    n, cut, left_out = (number(sizes[k]) for k in (1, 2, 3))
    assert n + left_out == cut and n >= 20, done.stdout
    m = re.search(r"preference accuracy on ([\d,]+) test pairs \(([\d,]+) decided\) of segments no query used, "
                  r"judged by the env reward: refit ([\d.]+), online model ([\d.]+)", done.stdout)
    assert number(m[1]) == min(2000, n * (n - 1) // 2), done.stdout
    refit, online = float(m[3]), float(m[4])
    # stated tolerance: within 0.05 of the online model's accuracy on the same judged pairs
    assert refit >= online - 0.05, done.stdout
    assert refit >= 0.7, done.stdout
    corr = re.search(r"env reward \(Pearson r\): refit ([-\d.]+)", done.stdout)
    assert float(corr[1]) > 0.5, done.stdout
    assert (logged_run.parent / "refit.pb").stat().st_size > 0


def test_offline_test_pairs_share_no_step_with_any_query(logged_run):
    from pbrl.bus import schema as S
    from offline.reward import refit, service_config

    result = refit(str(logged_run), service_config(str(logged_run), {"epochs": 1}))  # the fit is not checked
    test, (i, j) = result.test_set, result.pairs
    assert len(i) == result.test_pairs > 0 and len(test) == result.test_segments
    with LogReader(logged_run) as log:
        queries = [m.msg for m in log.messages(["queries/issued"])]
        logged = np.concatenate([S.unpack(m.msg.obs) for m in log.messages(["traj/*"])])
    # the reference: every env step some query showed, by its observation (Pendulum's are
    # continuous, so two steps never share one)
    shown = {row.tobytes() for q in queries for seg in (q.left, q.right) for row in S.unpack(seg.obs)}
    used = np.unique(np.concatenate([i, j]))
    assert (i < j).all() and len(set(zip(i.tolist(), j.tolist()))) == len(i)   # distinct pairs
    for k in used:
        assert not any(row.tobytes() in shown for row in test.obs[k]), f"test segment {k} has a queried step"
    # the test segments are logged steps, none in two of them
    logged_rows = {row.tobytes() for row in logged}
    rows = [row.tobytes() for seg in test.obs for row in np.unique(seg, axis=0)]
    assert set(rows) <= logged_rows and len(rows) == len(set(rows))
    # and no more is left out than the queries used: a queried segment overlaps at most two of
    # the cut ones (one where the service cut as the log does)
    queried = {(seg.source_id, seg.env_index, seg.episode_id, seg.start_step)
               for q in queries for seg in (q.left, q.right)}
    assert 0 < result.segments_queried <= 2 * len(queried)


def test_a_test_set_the_log_cannot_supply_is_refused_with_its_numbers(logged_run):
    done = pbrl("offline", "reward", str(logged_run), "--test-pairs", "1000000", timeout=120)
    assert done.returncode == 2, (done.stdout, done.stderr)
    m = re.search(r"--test-pairs 1,000,000 asks for more test pairs than the log has: of the ([\d,]+) segments "
                  r"its chunks cut into, ([\d,]+) share steps with a queried segment, which leaves ([\d,]+) no "
                  r"query used and at most ([\d,]+) distinct pairs of them; ask for --test-pairs (\d+) or fewer",
                  done.stderr)
    assert m, done.stderr
    cut, queried, left, most = (number(m[k]) for k in (1, 2, 3, 4))
    assert cut - queried == left and int(m[5]) == most == left * (left - 1) // 2


def test_relabeling_with_a_mistake_teacher_changes_about_epsilon_of_the_labels(logged_run):
    done = pbrl("offline", "reward", str(logged_run), "--teacher", "mistake", "--eps", "0.2")
    assert done.returncode == 0, done.stderr[-3000:]
    m = re.search(r"relabeled (\d+) queries: (\d+) answers changed", done.stdout)
    n, changed = int(m[1]), int(m[2])
    assert n >= 100
    assert 0.1 <= changed / n <= 0.3, done.stdout    # binomial(100, 0.2): 20 ± 4


@pytest.mark.timeout(600)
@pytest.mark.parametrize("device", ["cpu", "auto"])
def test_offline_refit_and_policy_training_run_on_cpu_and_auto(logged_run, device):
    import torch

    from offline.policy import OfflinePolicyConfig, train
    from offline.reward import refit, service_config

    if device == "auto" and torch.cuda.is_available():
        pytest.skip("auto is CUDA on this machine")
    cfg = service_config(str(logged_run), {"epochs": 2}, device)
    assert cfg.device == device
    fitted = refit(str(logged_run), cfg)
    assert fitted.model.device.type == "cpu" and 0 <= fitted.heldout_accuracy <= 1
    result = train(str(logged_run), OfflinePolicyConfig(updates=20, eval_episodes=1, device=device), fitted.model)
    assert all(p.device.type == "cpu" for p in result["policy"].parameters())
    assert np.isfinite(result["eval_return"])
    done = pbrl("offline", "reward", str(logged_run), "--device", device, "--set", "epochs=2")
    assert done.returncode == 0, done.stderr[-3000:]


@pytest.mark.parametrize("command", ["reward", "policy"])
def test_offline_commands_refuse_a_device_they_cannot_use_before_reading_the_log(tmp_path, command):
    import torch

    missing = str(tmp_path / "no-such-log.mcap")   # the device is refused first
    done = pbrl("offline", command, missing, "--device", "gpu", timeout=60)
    assert done.returncode == 2 and "'gpu' must be auto, cpu, cuda or cuda:N" in done.stderr, done.stderr
    if not torch.cuda.is_available():
        done = pbrl("offline", command, missing, "--device", "cuda", timeout=60)
        assert done.returncode == 2, done.stderr
        assert "--device 'cuda': torch sees no CUDA device on this machine" in done.stderr, done.stderr


@pytest.mark.timeout(600)
def test_offline_iql_on_the_logged_transitions_beats_a_random_policy(logged_run):
    done = pbrl("offline", "policy", str(logged_run), "--algo", "iql", "--updates", "6000",
                "--set", "hidden=[128,128]", timeout=560)
    assert done.returncode == 0, done.stderr[-3000:]
    m = re.search(r"eval return (-?[\d.]+) \(random policy (-?[\d.]+)\)", done.stdout)
    assert float(m[1]) > float(m[2]) + 300, done.stdout


def test_report_writes_plots_and_a_summary(logged_run, tmp_path):
    done = pbrl("report", str(logged_run), "--out", str(tmp_path / "report"))
    assert done.returncode == 0, done.stderr[-3000:]
    for name in ("returns_vs_steps", "returns_vs_labels", "accuracy_vs_labels", "labels_timeline"):
        png = (tmp_path / "report" / f"{name}.png").read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000, name
    assert re.search(r"evaluations: \d+; first", done.stdout), done.stdout
    assert "labeler-oracle: 100 labels" in done.stdout
    assert (tmp_path / "report" / "summary.txt").read_text().strip() == done.stdout.split("\nplots:")[0].strip()


def test_tensorboard_scalars_from_a_log(logged_run, tmp_path):
    done = pbrl("tensorboard", str(logged_run), "--out", str(tmp_path / "tb"))
    assert done.returncode == 0, done.stderr[-3000:]
    scalars = tensorboard_scalars(tmp_path / "tb")
    with LogReader(logged_run) as log:
        evals = [m.msg for m in log.messages(["metrics/evaluator"]) if "eval_return" in m.msg.values]
    assert evals
    assert [v for _, v in scalars["evaluator/eval_return"]] == pytest.approx([m.values["eval_return"] for m in evals])
    assert [s for s, _ in scalars["evaluator/eval_return"]] == [m.step for m in evals]


def test_a_truncated_log_is_refused_with_a_pointer_to_recover(logged_run, tmp_path):
    data = logged_run.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])     # what a killed writer leaves: no summary, no footer
    for args in (["report", str(cut)], ["offline", "reward", str(cut)], ["resume", str(cut)],
                 ["tensorboard", str(cut), "--out", str(tmp_path / "tb")],
                 ["offline", "policy", str(cut)], ["replay", str(cut), "--speed", "0"]):
        done = pbrl(*args, timeout=60)
        assert done.returncode == 2, (args, done.stdout, done.stderr)
        assert "pbrl log recover" in done.stderr, (args, done.stderr)


@pytest.mark.timeout(600)
def test_resume_continues_the_label_count_and_links_the_logs(procs, tmp_path):
    runs = tmp_path / "runs"
    p = procs.pbrl("local", "--runs-dir", str(runs), "--run", "first", *TINY, name="first")
    wait_for(lambda: accepted_labels(runs / "first") >= 30, 200, "30 labels")
    os.killpg(p.pid, signal.SIGINT)   # what the terminal sends on Ctrl-C
    assert procs.wait(p, 90) == 1, procs.output(p)[-3000:]
    assert "run first: interrupted" in procs.output(p)
    for name in ("router", "recorder", "reward-service", "learner", "labeler-oracle", "actor-0"):
        assert child_pid("first", name) is None, f"{name} still running after Ctrl-C"
    old_log = runs / "first" / "log.mcap"
    with LogReader(old_log) as log:           # finished and indexed: LogReader refuses anything else
        acks = [m.msg for m in log.messages(["acks/*"]) if m.msg.accepted]
        old_steps = sum(m.msg.obs.shape[0] for m in log.messages(["traj/*"]))
    carried = len(acks)

    r = procs.pbrl("resume", str(old_log), "--steps", "1500", name="resume")
    assert procs.wait(r, 400) == 0, procs.output(r)[-4000:]
    new_log = runs / "first-resumed" / "log.mcap"
    with LogReader(new_log) as log:
        meta = log.summary().metadata
        service = [m.msg.values for m in log.messages(["metrics/reward-service"])]
        new_acks = [m.msg for m in log.messages(["acks/*"]) if m.msg.accepted]
        learner = [m.msg.values for m in log.messages(["metrics/learner"])]
    assert meta["pbrl.resumed_from"]["run_id"] == "first"
    assert meta["pbrl.resumed_from"]["file"] == str(old_log.resolve())
    assert service[0]["labels"] >= carried                      # the count starts where it stopped
    assert new_acks and new_acks[0].labels_total == carried + 1  # and goes on from there
    assert service[-1]["labels"] <= 100                          # within the old run's budget
    assert learner[0]["env_steps"] >= old_steps - 64
    assert learner[-1]["env_steps"] >= old_steps + 1500 - 64


@pytest.mark.timeout(600)
def test_offline_label_then_compare_prints_a_row_per_method(logged_run, tmp_path):
    import json
    import shutil

    from pbrl.log.labels import read_labels

    run = tmp_path / "run"
    shutil.copytree(logged_run.parent, run)          # the session's run stays as it is
    segment = read_labels(str(run)).config["reward_service"]["segment_length"]
    done = pbrl("offline", "label", str(run), "--pairs", "40", "--segment", str(segment), timeout=120)
    assert done.returncode == 0, done.stderr[-3000:]
    assert f"labeled 40 pairs of {segment}-step segments" in done.stdout, done.stdout
    assert len(read_labels(str(run)).choices) == 100 + 40    # the run's own labels and the teacher's
    methods = ["iql-mlp", "iql-pt", "ipl", "cpl", "iql-env"]
    done = pbrl("offline", "compare", str(run), "--methods", ",".join(methods), "--seeds", "2",
                "--updates", "100", "--set", "eval_episodes=1", "--set", "cpl_pairs=16",
                "--reward-set", "epochs=5", "--json", str(tmp_path / "cmp.json"), timeout=560)
    assert done.returncode == 0, done.stderr[-3000:]
    rows = {line.split()[0]: line for line in done.stdout.splitlines() if line.split()[:1]
            and line.split()[0] in methods}
    assert list(rows) == methods, done.stdout
    for method, line in rows.items():
        assert re.search(r"\s2\s+-?[\d.]+ \[-?[\d.]+, -?[\d.]+\]", line), line   # mean [CI] over 2 seeds
        heldout, judged = re.findall(r"\s(0\.\d{3}|1\.000|-)(?=\s)", line)[:2]
        assert (heldout != "-") == (method != "iql-env"), line     # every method but the env reward's
        assert (judged != "-") == method.endswith(("mlp", "pt")), line   # the reward models
    figures = {r["method"]: r for r in json.loads((tmp_path / "cmp.json").read_text())["results"]}
    assert all(len(figures[m]["returns"]) == 2 for m in methods)
    assert 0.5 < figures["iql-mlp"]["judged_accuracy"] <= 1
    done = pbrl("offline", "compare", str(run), "--methods", "iql-mlp,ppo", timeout=60)
    assert done.returncode == 2 and "unknown method 'ppo': choose from iql-mlp" in done.stderr, done.stderr
