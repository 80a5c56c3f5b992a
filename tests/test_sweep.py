"""`pbrl sweep`: a grid of real `pbrl local` runs, interrupted and resumed; `pbrl sweep report` on
logs whose returns the test chose; the statistics against references computed here; sweep files
that are refused; the runs through `pbrl launch`."""

from __future__ import annotations

import json
import math
import os
import re
import signal
from pathlib import Path

import numpy as np
import pytest
import scipy.stats
import yaml

from conftest import child_pid, free_port, wait_for
from deploy.sweep import grammar, report, runner
from deploy.sweep import main as sweep_main
from deploy.launch import SSH
from pbrl.bus import schema as S
from pbrl import stats
from pbrl.config import ConfigError
from pbrl.log.curves import read_run, run_finished
from pbrl.log.reader import LogReader
from pbrl.log.recorder import LogWriter

# a Pendulum-v1 run on the true reward (no reward service, no labeler) of a few seconds' training
FAST_BASE = {
    "local": {"method": "sac", "steps": 600, "restart_backoff_s": 0.5},
    "learner": {"eval_every_steps": 200, "eval_episodes": 1,
                "sac": {"learning_starts": 200, "hidden": [32, 32], "batch_size": 32, "utd_ratio": 0.25}},
}
LRS = [0.0003, 0.001]


def write_sweep(tmp_path: Path, doc: dict, name: str = "sweep.yaml") -> Path:
    path = tmp_path / name
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


# ---------------------------------------------------------------- real runs


@pytest.mark.timeout(300)
def test_a_sweep_runs_every_run_survives_ctrl_c_and_resumes_without_rerunning_finished_runs(procs, tmp_path):
    """2 settings x 2 seeds, one at a time. SIGINT once the first run has finished and the second
    is recording: the second stops cleanly (its log finished, its roles gone) and the sweep says
    how to resume. The same command again skips the first run (its log untouched), moves the
    stopped one aside and runs the other three."""
    path = write_sweep(tmp_path, {"name": "lr", "base": FAST_BASE,
                                  "grid": {"learner.sac.lr": LRS}, "seeds": 2})
    out = tmp_path / "out"
    args = ["sweep", str(path), "--out", str(out), "--parallel", "1"]
    first, second = "lr-0.0003_seed0", "lr-0.001_seed0"
    runs = [first, second, "lr-0.0003_seed1", "lr-0.001_seed1"]

    sweep = procs.pbrl(*args, name="sweep-1")
    wait_for(lambda: run_finished(out / first) or sweep.poll() is not None, 120, "the first run to finish")
    assert run_finished(out / first), procs.output(sweep)[-3000:]
    # the recorder prints this once its signal handlers are in place (before, a SIGINT kills it
    # with its log unfinished)
    recording = out / second / "logs" / "recorder.log"
    wait_for(lambda: (recording.exists() and "recording run" in recording.read_text())
             or sweep.poll() is not None, 60, "the second run's recorder")
    assert sweep.poll() is None, procs.output(sweep)[-3000:]
    kept = os.stat(out / first / "log.mcap")
    os.kill(sweep.pid, signal.SIGINT)
    assert procs.wait(sweep, 90) == runner.EXIT_INTERRUPTED, procs.output(sweep)[-3000:]
    text = procs.output(sweep)
    assert "interrupted: 1 of 4 runs finished (1 stopped, 2 not started)" in text, text[-2000:]
    assert f"Resume with: pbrl sweep {path} --out {out} --parallel 1" in text
    assert "run lr-0.001_seed0: interrupted" in (out / second / "stdout.txt").read_text()
    assert child_pid(second, "learner") is None and child_pid(second, "actor-0") is None
    with LogReader(out / second) as log:        # stopped in order: the recorder finished the log
        assert log.summary().message_count > 0
    assert not run_finished(out / second)
    assert not (out / runs[2]).exists()

    again = procs.pbrl(*args, name="sweep-2")
    assert procs.wait(again, 150) == 0, procs.output(again)[-3000:]
    text = procs.output(again)
    assert "1 finished already, skipped" in text and f"{first}: started" not in text, text[-2000:]
    assert f"{second}: its unfinished folder moved to {second}.interrupted-1" in text
    after = os.stat(out / first / "log.mcap")
    assert (after.st_ino, after.st_mtime_ns, after.st_size) == (kept.st_ino, kept.st_mtime_ns, kept.st_size)
    with LogReader(out / f"{second}.interrupted-1") as log:   # moved, not deleted
        assert log.summary().message_count > 0

    for run, (lr, seed) in zip(runs, [(LRS[0], 0), (LRS[1], 0), (LRS[0], 1), (LRS[1], 1)]):
        curve = read_run(out / run)
        assert curve.finished and curve.steps[0] == 0 and curve.steps[-1] >= 600, (run, curve)
        with LogReader(out / run) as log:   # the setting and the seed reached the run's roles
            config = log.summary().config
        assert config["learner"]["sac"]["lr"] == lr and config["local"]["seed"] == seed
        assert config["learner"]["seed"] == seed and config["learner"]["sac"]["hidden"] == [32, 32]
    plan = yaml.safe_load((out / runner.PLAN_FILE).read_text())
    assert [r["run"] for r in plan["runs"]] == runs
    assert [s["name"] for s in plan["settings"]] == ["lr=0.0003", "lr=0.001"]

    result = report.report(out, resamples=2000)
    assert [len(s.curves) for s in result.settings] == [2, 2]
    assert result.settings[0].final_return.values == [read_run(out / r).final_return for r in runs[::2]]
    assert (out / "report.md").exists() and (out / "returns_vs_steps.png").exists()


@pytest.mark.timeout(120)
def test_a_sweep_runs_through_pbrl_launch_on_a_cluster_file(procs, tmp_path):
    """One run through pbrl launch on a one-host cluster file: the roles take their settings from
    --set arguments alone, the recorder writes the run folder's log with the run's config."""
    endpoint = f"tls/127.0.0.1:{free_port()}"   # per-role certificates and the router's ACL
    cluster = write_sweep(tmp_path, {"connect": endpoint, "restart_backoff_s": 0.5,
                                     "certs": str(tmp_path / "certs" / "{run}"), "hosts": {"here": {"roles": [
        {"role": "router", "args": ["--listen", endpoint]}, {"role": "recorder"}, {"role": "learner"},
        {"role": "evaluator"}, {"role": "actor", "id": "actor-0"}]}}}, "cluster.yaml")
    path = write_sweep(tmp_path, {"name": "c", "base": FAST_BASE, "settings": {"fast": {"learner.sac.lr": 0.001}},
                                  "seeds": [3]})
    out = tmp_path / "out"
    p = procs.pbrl("sweep", str(path), "--out", str(out), "--cluster", str(cluster), name="sweep-cluster")
    assert procs.wait(p, 100) == 0, procs.output(p)[-3000:]
    assert "through pbrl launch" in procs.output(p)
    run_dir = out / "fast_seed3"
    curve = read_run(run_dir)
    assert curve.finished and curve.total_env_steps == 600
    with LogReader(run_dir) as log:
        config = log.summary().config
    assert config["learner"]["sac"]["lr"] == 0.001 and config["local"]["seed"] == 3
    learner_log = (run_dir / "logs" / "learner.log").read_text()
    assert "--set sac.lr=0.001" in learner_log and "--set seed=3" in learner_log
    assert "--seed 300" in (run_dir / "logs" / "actor-0.log").read_text()


# ---------------------------------------------------------------- what runs are made


def test_grid_and_named_settings_make_readable_runs_with_the_seed_in_local_seed(tmp_path):
    sweep = grammar.sweep_from_dict({
        "name": "acq", "base": {"local": {"steps": 2000}, "reward_service": {"epochs": 30}},
        "grid": {"reward_service.acquisition": ["disagreement", "bald"],
                 "reward_service.retrain": ["scratch", "finetune"],
                 "learner.sac.hidden": [[64, 64]]},
        "settings": {"true-reward": {"local.method": "sac"}}, "seeds": [0, 4]}, "acq.yaml")
    names = [s.name for s in sweep.settings]
    assert names == ["acquisition=disagreement,retrain=scratch,hidden=[64,64]",
                     "acquisition=disagreement,retrain=finetune,hidden=[64,64]",
                     "acquisition=bald,retrain=scratch,hidden=[64,64]",
                     "acquisition=bald,retrain=finetune,hidden=[64,64]", "true-reward"]
    runs = sweep.runs()
    assert len(runs) == 10 and runs[0].run == "acquisition-disagreement_retrain-scratch_hidden-64-64_seed0"
    assert [r.run for r in runs[4:6]] == ["true-reward_seed0",
                                          "acquisition-disagreement_retrain-scratch_hidden-64-64_seed4"]
    config = sweep.config(runs[3])
    assert config == {"local": {"steps": 2000, "seed": 0},
                      "reward_service": {"epochs": 30, "acquisition": "bald", "retrain": "finetune"},
                      "learner": {"sac": {"hidden": [64, 64]}}}
    # pbrl local resolves each run's config: the setting's keys reach the role sections
    local, sections = grammar.resolve_run(sweep, runs[5], tmp_path)
    assert (local.seed, local.run, local.runs_dir) == (4, runs[5].run, str(tmp_path))
    assert sections["reward_service"]["acquisition"] == "disagreement" and sections["learner"]["seed"] == 4
    # two keys that end alike are named in full; no grid and no settings: the base alone
    twin = grammar.sweep_from_dict({"grid": {"learner.seed": [1], "reward_service.seed": [2]}, "seeds": 1},
                                   "t.yaml", "t")
    assert twin.settings[0].name == "learner.seed=1,reward_service.seed=2"
    assert [r.run for r in grammar.sweep_from_dict({"seeds": 2}, "b.yaml", "b").runs()] == ["base_seed0", "base_seed1"]


def test_the_launch_of_a_run_on_a_cluster_file(tmp_path):
    from deploy.launch import load_cluster

    sweep = grammar.sweep_from_dict({"base": FAST_BASE, "grid": {"learner.sac.lr": [0.001]}, "seeds": [0, 1]},
                               "s.yaml", "s")
    cluster = write_sweep(tmp_path, {"connect": "tls/10.0.0.1:7447", "config": "deploy/run.yaml", "hosts": {
        "head": {"roles": [{"role": "router", "args": ["--listen", "tls/0.0.0.0:7447"]},
                           {"role": "recorder", "args": ["--out", "runs/{run}/log.mcap"]}, "learner", "evaluator"]},
        "worker": {"ssh": "pbrl@10.0.0.2", "workdir": "pbrl", "python": ".venv/bin/python", "roles": [
            {"role": "actor", "id": "actor-0", "args": ["--seed", "0"]}, {"role": "actor", "id": "actor-1"}]}}},
        "cluster.yaml")
    out = tmp_path / "out"
    planned = sweep.runs()[1]
    launch = runner.cluster_launch(sweep, planned, out, cluster, python="py")
    run_dir = out / "lr-0.001_seed1"
    assert launch.argv == ["py", "-m", "pbrl.cli", "launch", str(run_dir / "cluster.yaml"), "--run",
                           "lr-0.001_seed1", "--out", str(run_dir)]
    run_dir.mkdir(parents=True)
    for name, text in launch.files.items():
        (run_dir / name).write_text(text)
    generated, kids = load_cluster(str(run_dir / "cluster.yaml"))
    assert generated.run == "lr-0.001_seed1" and generated.config == "deploy/run.yaml"   # its bus settings
    by_name = {k.name: k for k in kids}
    recorder = by_name["recorder"].argv
    assert recorder[recorder.index("--out") + 1] == str(run_dir / "log.mcap")
    # pbrl launch gives the recorder the cluster's config: too; the later flag, the run's, wins
    assert recorder[len(recorder) - 1 - recorder[::-1].index("--run-config") + 1] == str(run_dir / "config.yaml")
    assert recorder.count("--out") == 1
    learner = by_name["learner"].argv
    sets = {learner[i + 1] for i, a in enumerate(learner) if a == "--set"}
    # the whole section, so the keys of the cluster's config: (HalfCheetah-v5, 100,000 steps) give way
    assert {"sac.lr=0.001", "seed=1", "total_env_steps=600", "eval_every_steps=200", "sac.hidden=[32, 32]",
            "sac.batch_size=32", "env=Pendulum-v1", "sac.gamma=0.99", "reward=env"} <= sets, sets
    evaluator = by_name["evaluator"].argv   # the learner section's evaluation keys, and only those
    sets = {evaluator[i + 1] for i, a in enumerate(evaluator) if a == "--set"}
    assert {"seed=1", "eval_every_steps=200", "env=Pendulum-v1", "reward=env"} <= sets, sets
    assert not any(s.startswith(("sac.", "total_env_steps")) for s in sets), sets
    actors = [by_name["actor-0"], by_name["actor-1"]]
    assert [a.argv[a.argv.index("--seed") + 1] for a in actors] == ["100", "101"]
    assert all(a.argv.count("--seed") == 1 for a in actors)
    assert actors[0].command("x")[:8] == [*SSH, "pbrl@10.0.0.2"]
    config = yaml.safe_load(launch.files["config.yaml"])
    assert config["learner"]["sac"]["lr"] == 0.001 and config["connect"] == ["tls/10.0.0.1:7447"]

    # the recorder must write here; runs in parallel would start the router twice
    remote = write_sweep(tmp_path, {"hosts": {"w": {"ssh": "u@h", "roles": ["recorder", "learner"]}}}, "remote.yaml")
    with pytest.raises(ConfigError, match="run the recorder on this host"):
        runner.cluster_launch(sweep, planned, out, remote)
    with pytest.raises(ConfigError, match="same endpoint"):
        runner.SweepRunner(sweep, out, 2, str(cluster))
    fixed_port = grammar.sweep_from_dict({"base": {"local": {"port": 7447}}, "seeds": 2}, "p.yaml", "p")
    with pytest.raises(ConfigError, match="local.port is set"):
        runner.SweepRunner(fixed_port, out, 2).run()
    learned = grammar.sweep_from_dict({"base": {"local": {"method": "pebble"}}, "seeds": 1}, "l.yaml", "l")
    with pytest.raises(ConfigError, match="no reward-service and no labeler role"):
        runner.cluster_launch(learned, learned.runs()[0], out, cluster)


# ---------------------------------------------------------------- the report


def write_log(run_dir: Path, run: str, total_steps: int, evals: list[tuple], acks: list[tuple] = ()) -> None:
    """A run's log written with the recorder's LogWriter: ``evals`` (log time, env steps, eval
    return, success or None) as the learner's Metrics, ``acks`` (log time, labels_total) as the
    reward service's LabelAcks, and the run config's learner.total_env_steps as metadata."""
    run_dir.mkdir(parents=True)
    writer = LogWriter(run_dir / "log.mcap", reserve=None)
    writer.metadata("pbrl.run", {"run_id": run, "segment": "0"})
    writer.metadata("pbrl.config", {"json": json.dumps({"learner": {"total_env_steps": total_steps}})})
    items = [(t, "eval", e) for t, *e in evals] + [(t, "ack", a) for t, *a in acks]
    for seq, (log_time, kind, item) in enumerate(sorted(items, key=lambda x: x[0])):
        if kind == "eval":
            steps, value, success = item
            msg = S.Metrics(role="learner", step=steps)
            msg.values.update({"env_steps": steps, "eval_env_steps": steps, "eval_return": value})
            if success is not None:
                msg.values["eval_success"] = success
            topic, cls, source = f"pbrl/{run}/metrics/learner", S.Metrics, "learner"
        else:
            msg = S.LabelAck(query_id=f"q{seq}", labeler_id="labeler-oracle", accepted=True, labels_total=item[0])
            topic, cls, source = f"pbrl/{run}/acks/labeler-oracle", S.LabelAck, "reward-service"
        S.stamp(msg.header, run, source, seq)
        writer.write(topic, cls, S.encode(msg), log_time, msg.header.stamp_ns, seq)
    writer.finish()


def reference_bootstrap(values, statistic, resamples=10_000, seed=0) -> tuple[float, float]:
    """The percentile bootstrap written out: resample the seeds with replacement, take the 2.5th
    and 97.5th percentiles of the statistic."""
    x = np.asarray(values, float)
    rng = np.random.default_rng(seed)
    estimates = [statistic(row) for row in x[rng.integers(0, len(x), size=(resamples, len(x)))]]
    return float(np.percentile(estimates, 2.5)), float(np.percentile(estimates, 97.5))


def trapezoid_mean(xs, ys) -> float:
    area = sum((ys[i] + ys[i + 1]) / 2 * (xs[i + 1] - xs[i]) for i in range(len(xs) - 1))
    return area / (xs[-1] - xs[0])


def test_report_statistics_against_references_computed_here(tmp_path, capsys):
    sweep = grammar.sweep_from_dict({"name": "rep", "grid": {"reward_service.acquisition": ["bald", "uniform"]},
                                "seeds": 5}, "rep.yaml")
    out = tmp_path / "rep"
    runner.write_plan(sweep, out)
    total = 1000
    steps = [0, 500, 1000]
    # bald: five seeds, their final returns spread so that the IQM (middle three) differs from the mean
    bald_returns = {0: [-900, -400, -150.0], 1: [-950, -600, -210.0], 2: [-880, -300, -120.0],
                    3: [-990, -800, -700.0], 4: [-910, -200, -100.0]}
    bald_success = {0: 1.0, 1: 0.5, 2: 1.0, 3: 0.0, 4: 1.0}
    # labels held at each evaluation: acks land between the evaluations
    bald_labels = {0: [0, 40, 100], 1: [0, 30, 90], 2: [0, 50, 100], 3: [0, 20, 80], 4: [0, 60, 100]}
    for seed in range(5):
        t = [10, 20, 30]
        acks = [(t[i] - 1, bald_labels[seed][i]) for i in (1, 2)]
        evals = [(t[i], steps[i], bald_returns[seed][i], bald_success[seed] if i == 2 else 0.0) for i in range(3)]
        evals.append((40, steps[2], 99.0, 1.0))   # a later metrics message repeats the last evaluation
        write_log(out / f"acquisition-bald_seed{seed}", f"acquisition-bald_seed{seed}", total, evals,
                  acks + [(35, 500)])
    uniform_final = [-500.0, -450.0, -700.0, -520.0]
    for seed in range(4):
        write_log(out / f"acquisition-uniform_seed{seed}", f"u{seed}", total,
                  [(10, 0, -1000.0, None), (20, 1000, uniform_final[seed], None)], [(15, 50 + seed)])
    # seed 4 of uniform stopped halfway: left out, and listed
    write_log(out / "acquisition-uniform_seed4", "u4", total, [(10, 0, -1000.0, None), (20, 500, 0.0, None)])

    assert sweep_main.report_main([str(out), "--threshold", "-250"]) == 0
    printed = capsys.readouterr().out
    result = report.collect(out, threshold=-250)
    bald, uniform = result.settings

    finals = [bald_returns[s][-1] for s in range(5)]
    assert bald.final_return.values == finals
    assert bald.final_return.mean == pytest.approx(np.mean(finals))
    assert bald.final_return.iqm == pytest.approx(scipy.stats.trim_mean(finals, 0.25))
    assert bald.final_return.iqm == pytest.approx(np.mean(sorted(finals)[1:4]))   # not the mean
    assert bald.final_return.iqm != pytest.approx(bald.final_return.mean)
    assert bald.final_return.ci == pytest.approx(reference_bootstrap(finals, np.mean))
    independent = scipy.stats.bootstrap((finals,), np.mean, n_resamples=10_000, method="percentile",
                                        random_state=12345).confidence_interval
    width = max(finals) - min(finals)
    assert abs(bald.final_return.ci[0] - independent.low) < 0.03 * width
    assert abs(bald.final_return.ci[1] - independent.high) < 0.03 * width

    aucs = [trapezoid_mean(steps, bald_returns[s]) for s in range(5)]
    assert bald.auc.values == pytest.approx(aucs)
    assert bald.auc.iqm == pytest.approx(scipy.stats.trim_mean(aucs, 0.25))
    assert bald.auc.ci == pytest.approx(reference_bootstrap(aucs, np.mean))
    assert bald.final_success.values == [1.0, 0.5, 1.0, 0.0, 1.0]
    assert bald.final_success.mean == pytest.approx(0.7)

    # the first evaluation at >= -250: seeds 0, 1, 2 at 1000 steps, seed 4 at 500, seed 3 never
    assert bald.labels_to_threshold == [100, 90, 100, math.inf, 60]
    assert bald.median_labels_to_threshold == 100
    assert uniform.runs == [f"acquisition-uniform_seed{s}" for s in range(4)]
    assert uniform.final_return.iqm == pytest.approx(scipy.stats.trim_mean(uniform_final, 0.25))
    assert uniform.final_success is None and uniform.labels_to_threshold == [math.inf] * 4
    assert math.isinf(uniform.median_labels_to_threshold)
    assert len(uniform.missing) == 1 and "acquisition-uniform_seed4 (unfinished: 500 of 1,000" in uniform.missing[0]

    text = (out / "report.md").read_text()
    assert text in printed
    lo, hi = bald.final_return.ci
    assert (f"| acquisition=bald | 5 | {np.mean(finals):,.1f} | [{lo:,.1f}, {hi:,.1f}] | "
            f"{scipy.stats.trim_mean(finals, 0.25):,.1f} |") in text
    assert ("| acquisition=bald | 5 | 4/5 | 100 | seed 0: 100, seed 1: 90, seed 2: 100, seed 3: not reached, "
            "seed 4: 60 |") in text
    assert "| acquisition=uniform | 4 | 0/4 | not reached |" in text
    assert "## Final success rate" in text and "| acquisition=uniform | 4 | – | – | – |" in text
    for name in ("returns_vs_steps.png", "returns_vs_labels.png", "success_vs_steps.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name


def test_statistics_match_scipy_and_the_band_matches_the_interval():
    rng = np.random.default_rng(7)
    for n in range(1, 13):
        x = rng.normal(size=n)
        assert stats.iqm(x) == pytest.approx(scipy.stats.trim_mean(x, 0.25)), n
        assert stats.mean(x) == pytest.approx(np.mean(x))
    x = rng.normal(size=6)
    lo, hi = stats.bootstrap_ci(x, stats.iqm, resamples=4000, seed=3)
    assert (lo, hi) == pytest.approx(reference_bootstrap(x, lambda v: scipy.stats.trim_mean(v, 0.25), 4000, 3))
    assert stats.bootstrap_ci([2.5], resamples=100) == (2.5, 2.5)
    curves = rng.normal(size=(5, 4))
    low, high = stats.bootstrap_band(curves, resamples=3000, seed=1)
    for j in range(4):   # the same resampled seeds at every point: each point is that point's interval
        assert (low[j], high[j]) == pytest.approx(stats.bootstrap_ci(curves[:, j], resamples=3000, seed=1))
    with pytest.raises(ValueError):
        stats.bootstrap_ci([])


# ---------------------------------------------------------------- refused sweep files


@pytest.mark.parametrize("doc, message", [
    ({"grids": {}, "seeds": 1}, "unknown key(s) grids; a sweep file has name, base, grid, settings, seeds"),
    ({"grid": {"acquisition": ["bald"]}, "seeds": 1}, "key 'acquisition' must be SECTION.KEY"),
    ({"grid": {"reward.acquisition": ["bald"]}, "seeds": 1}, "no section 'reward'; the sections are"),
    ({"grid": {"learner.sac.lr": 0.001}, "seeds": 1}, r"grid.learner.sac.lr must be a non-empty list of values"),
    ({"grid": {"learner.sac.lr": []}, "seeds": 1}, r"grid.learner.sac.lr must be a non-empty list"),
    ({"grid": {"local.seed": [1, 2]}, "seeds": 1}, "'local.seed' is set by the sweep (seeds:)"),
    ({"base": {"local": {"seed": 3}}, "seeds": 1}, r"base.local.seed is set by the sweep"),
    ({"base": {"lerner": {"algo": "sac"}}, "seeds": 1}, "base.lerner: no such section"),
    ({"grid": {"learner.sac.lr": [0.001]}}, "no seeds: give a count (seeds: 3"),
    ({"seeds": 0}, "seeds must be at least 1"),
    ({"seeds": [0, 0]}, "repeat a seed"),
    ({"seeds": "three"}, "give a count"),
    ({"name": "a/b", "seeds": 1}, "name 'a/b' must be letters"),
    ({"settings": {"a b": {}}, "seeds": 1}, "name 'a b' must use only letters"),
    ({"settings": {"x": "sac"}, "seeds": 1}, r"settings.x must be a mapping of SECTION.KEY to a value"),
    ({"grid": {"learner.sac.lr": [0.001]}, "settings": {"lr-0.001": {}}, "seeds": 1},
     "settings 'lr=0.001' and 'lr-0.001' make the same run id 'lr-0.001_seed0'"),
    ({"settings": {"x": {"learner.sac": 5, "learner.sac.tau": 1}}, "seeds": 1}, "goes inside 'learner.sac'"),
    ({"settings": {"x": {"learner.sac.tau": 1, "learner.sac": 5}}, "seeds": 1}, "so are keys inside it"),
])
def test_bad_sweep_files_are_refused_by_key(tmp_path, doc, message):
    path = write_sweep(tmp_path, doc)
    with pytest.raises(ConfigError, match=re.escape(message)):
        sweep = grammar.load_sweep(path)
        runner.local_launch(sweep, sweep.runs()[0], tmp_path / "out")


def test_keys_pbrl_local_refuses_stop_the_sweep_before_any_run_starts(procs, tmp_path):
    path = write_sweep(tmp_path, {"base": FAST_BASE, "grid": {"learner.sac.bogus": [1]}, "seeds": 1})
    out = tmp_path / "out"
    with pytest.raises(ConfigError, match=r"setting 'bogus=1', seed 0: unknown key\(s\) bogus in learner.sac"):
        runner.SweepRunner(grammar.load_sweep(path), out, 1).run()
    path = write_sweep(tmp_path, {"base": FAST_BASE, "settings": {"m": {"local.method": "pebbel"}}, "seeds": 1})
    p = procs.pbrl("sweep", str(path), "--out", str(out), name="bad-method")
    assert procs.wait(p, 60) == 2
    assert "pbrl sweep: error: " in procs.output(p) and "local.method 'pebbel' is not one of" in procs.output(p)
    assert not out.exists(), "nothing is created for a refused sweep"
    p = procs.pbrl("sweep", "report", str(tmp_path), name="no-plan")
    assert procs.wait(p, 60) == 2 and f"holds no {runner.PLAN_FILE}" in procs.output(p)


def test_a_finished_run_made_with_other_settings_is_not_skipped_silently(tmp_path):
    sweep = grammar.sweep_from_dict({"base": FAST_BASE, "seeds": 1}, "s.yaml", "s")
    out = tmp_path / "out"
    run_dir = out / "base_seed0"
    write_log(run_dir, "base_seed0", 600, [(10, 600, -100.0, None)])
    (run_dir / runner.RUN_CONFIG_FILE).write_text(yaml.safe_dump({"local": {"steps": 900, "seed": 0}}))
    with pytest.raises(ConfigError, match="finished with other settings"):
        runner.SweepRunner(sweep, out, 1).run()
    # the same settings: finished, skipped, nothing started
    (run_dir / runner.RUN_CONFIG_FILE).write_text(yaml.safe_dump(sweep.config(sweep.runs()[0])))
    assert runner.SweepRunner(sweep, out, 1).run() == 0
    assert sorted(p.name for p in out.iterdir()) == [".sweep.lock", "base_seed0", runner.PLAN_FILE]


def test_unfinished_folders_are_moved_aside_never_deleted(tmp_path):
    run_dir = tmp_path / "r_seed0"
    for n in (1, 2):
        run_dir.mkdir()
        (run_dir / "stdout.txt").write_text(str(n))
        assert runner.move_aside(run_dir) == tmp_path / f"r_seed0.interrupted-{n}"
    assert (tmp_path / "r_seed0.interrupted-2" / "stdout.txt").read_text() == "2"
    assert (tmp_path / "r_seed0.interrupted-1" / "stdout.txt").read_text() == "1"
