"""Running a sweep: the sweep folder's plan (``sweep-plan.yaml``) and each run's files, the
command line of each run (``pbrl local``, or ``pbrl launch`` on a cluster file), and the runner
that starts them K at a time, skips the finished ones on a resume and moves unfinished folders
aside (deploy/sweep/main.py says how it behaves)."""

from __future__ import annotations

import fcntl
import itertools
import os
import shlex
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from dataclasses import asdict, dataclass, fields, is_dataclass
from pathlib import Path
from typing import Any

import yaml

from deploy.run_rules import (LEARNED_REWARD_ROLES, actor_seed, config_file, learns_reward, log_file,
                              reward_service_state_dir)
from deploy.sweep.grammar import PlannedRun, Sweep, resolve_run
from pbrl.config import ConfigError, load_yaml
from pbrl.log.curves import read_run, run_finished
from pbrl.log.reader import LogError
from pbrl.process import supervised_env

SWEEPS_DIR = Path("runs") / "sweeps"
PLAN_FILE = "sweep-plan.yaml"          # in the sweep folder: the settings and runs
RUN_CONFIG_FILE = "sweep-config.yaml"  # in a run folder: the --config its pbrl local got
RUN_OUTPUT_FILE = "stdout.txt"         # in a run folder: its pbrl local's (or launch's) output
LOCK_FILE = ".sweep.lock"
EXIT_INTERRUPTED = 130


# -- the sweep folder


def write_plan(sweep: Sweep, out_dir: Path) -> Path:
    """``DIR/sweep-plan.yaml``: the settings (name, overrides) and the runs (id, setting, seed)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    plan = {"name": sweep.name, "source": sweep.source, "base": sweep.base, "seeds": sweep.seeds,
            "settings": [{"name": s.name, "overrides": s.overrides} for s in sweep.settings],
            "runs": [{"run": r.run, "setting": r.setting.name, "seed": r.seed} for r in sweep.runs()]}
    path = out_dir / PLAN_FILE
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(yaml.safe_dump(plan, sort_keys=False))
    os.replace(tmp, path)
    return path


def read_plan(sweep_dir: Path) -> dict:
    path = Path(sweep_dir) / PLAN_FILE
    if not path.exists():
        raise ConfigError(f"{sweep_dir} holds no {PLAN_FILE}: give the folder `pbrl sweep` ran in "
                          f"(default {SWEEPS_DIR}/<name>)")
    plan = load_yaml(path)
    if not isinstance(plan.get("runs"), list) or not isinstance(plan.get("settings"), list):
        raise ConfigError(f"{path} lists no settings and runs: rerun `pbrl sweep` to rewrite it")
    return plan


def move_aside(run_dir: Path) -> Path:
    """Rename an unfinished run's folder to ``<run>.interrupted-N`` (the first N free)."""
    for n in itertools.count(1):
        target = run_dir.with_name(f"{run_dir.name}.interrupted-{n}")
        if not target.exists():
            os.rename(run_dir, target)
            return target
    raise AssertionError("unreachable")


# -- running


@dataclass
class Launch:
    """One run's command line and the files written for it before it starts."""

    argv: list[str]
    files: dict[str, str]                # file name in the run folder -> its text


def _flat_keys(values: dict, cls: type, prefix: str = "") -> dict[str, Any]:
    """Every key of a resolved section, a nested section's keys dotted (``sac.lr``)."""
    out: dict[str, Any] = {}
    defaults = cls()
    for f in fields(cls):
        if is_dataclass(getattr(defaults, f.name)):
            out.update(_flat_keys(values.get(f.name) or {}, type(getattr(defaults, f.name)), f"{prefix}{f.name}."))
        else:
            out[f"{prefix}{f.name}"] = values.get(f.name)
    return out


def _set_value(value: Any) -> str:
    """A value as ``--set KEY=VALUE`` gives it back (the role reads VALUE as YAML)."""
    text = yaml.safe_dump(value, default_flow_style=True, width=2 ** 31).strip()
    return text[:-len("\n...")].strip() if text.endswith("\n...") else text


def _replace_flag(args: list[str], flag: str, value: str) -> list[str]:
    """``args`` without ``flag`` (``flag VALUE`` or ``flag=VALUE``), then ``flag value``."""
    out, skip = [], False
    for a in args:
        if skip:
            skip = False
            continue
        if a == flag:
            skip = True
            continue
        if not a.startswith(flag + "="):
            out.append(a)
    return [*out, flag, value]


def local_launch(sweep: Sweep, planned: PlannedRun, out_dir: Path, python: str = sys.executable) -> Launch:
    resolve_run(sweep, planned, out_dir)
    run_dir = out_dir / planned.run
    return Launch([python, "-m", "pbrl.cli", "local", "--config", str(run_dir / RUN_CONFIG_FILE),
                   "--run", planned.run, "--runs-dir", str(out_dir)],
                  {RUN_CONFIG_FILE: yaml.safe_dump(sweep.config(planned), sort_keys=False)})


def cluster_launch(sweep: Sweep, planned: PlannedRun, out_dir: Path, cluster_path: str | Path,
                   python: str = sys.executable) -> Launch:
    """The run through ``pbrl launch``: the cluster file with the run's id, its recorder writing
    the run folder's log and every role given its whole resolved section as --set arguments."""
    from deploy.launch import ClusterConfig, HostEntry, RoleEntry, children
    from deploy.roles import ROLES
    from pbrl.config import from_dict

    local, sections = resolve_run(sweep, planned, out_dir)
    where = str(cluster_path)
    values = load_yaml(cluster_path)
    from_dict(ClusterConfig, values, where)
    run_dir = out_dir / planned.run
    role_classes = {name: role.config_type() for name, role in ROLES.items() if role.section}
    hosts, actors, roles_seen = {}, 0, set()
    for host_name, host_values in (values.get("hosts") or {}).items():
        host = from_dict(HostEntry, host_values or {}, f"{where}: hosts.{host_name}")
        entries = []
        for i, entry_values in enumerate(host.roles):
            entry = asdict(from_dict(RoleEntry, {"role": entry_values} if isinstance(entry_values, str)
                                     else entry_values, f"{where}: hosts.{host_name}.roles[{i}]"))
            role, args = entry["role"], [str(a) for a in entry["args"]]
            roles_seen.add(role)
            if role == "recorder":
                if host.ssh or host.exec:
                    raise ConfigError(f"{where}: hosts.{host_name} runs the recorder through "
                                      f"{'ssh' if host.ssh else 'exec'}: the sweep reads each run's "
                                      "log here, so run the recorder on this host (a host without "
                                      "ssh or exec)")
                args = _replace_flag(args, "--out", str(log_file(run_dir)))
                args = _replace_flag(args, "--run-config", str(config_file(run_dir)))
            elif role == "reward-service" and not (host.ssh or host.exec) \
                    and "--state-dir" not in args:
                args += ["--state-dir", str(reward_service_state_dir(run_dir))]
            if role in role_classes:
                section = ROLES[role].section
                # every key, not only those off their defaults: the role sections of the cluster
                # file's config: (which the roles still read, for its bus settings) are overridden
                for key, value in _flat_keys(sections[section], role_classes[role]).items():
                    args += ["--set", f"{key}={_set_value(value)}"]
            elif role == "evaluator":  # it reads its keys from the learner's section
                from learner.config import EvaluatorConfig

                for f in fields(EvaluatorConfig):
                    args += ["--set", f"{f.name}={_set_value(sections['learner'][f.name])}"]
            if role == "actor":
                seed = actor_seed(sections["actor"]["seed"], local.seed, actors)
                args = _replace_flag(args, "--seed", str(seed))
                actors += 1
            entries.append({**entry, "args": args})
        hosts[host_name] = {**host_values, "roles": entries}
    if learns_reward(sections) and not set(LEARNED_REWARD_ROLES) <= roles_seen:
        raise ConfigError(f"{sweep.source}: setting {planned.setting.name!r} learns the reward from "
                          f"labels, but {where} has no " + " and no ".join(
                              r for r in LEARNED_REWARD_ROLES if r not in roles_seen) + " role")
    generated = {**values, "run": planned.run, "hosts": hosts}
    children(from_dict(ClusterConfig, generated, where), where)   # the same checks pbrl launch makes
    config = {"mode": "client", "connect": [generated.get("connect", ClusterConfig.connect)],
              "local": asdict(local), **sections}
    return Launch([python, "-m", "pbrl.cli", "launch", str(run_dir / "cluster.yaml"), "--run", planned.run,
                   "--out", str(run_dir)],
                  {"cluster.yaml": yaml.safe_dump(generated, sort_keys=False),
                   config_file(run_dir).name: yaml.safe_dump(config, sort_keys=False),
                   RUN_CONFIG_FILE: yaml.safe_dump(sweep.config(planned), sort_keys=False)})


def _has_router(cluster_path: str | Path) -> bool:
    values = load_yaml(cluster_path)
    return any((r if isinstance(r, str) else (r or {}).get("role")) == "router"
               for host in (values.get("hosts") or {}).values() for r in (host or {}).get("roles", []))


def default_parallel() -> int:
    return max(1, (os.cpu_count() or 1) // 2)


@dataclass
class _Running:
    planned: PlannedRun
    proc: subprocess.Popen
    started: float


class SweepRunner:
    """Runs a sweep's unfinished runs, ``parallel`` at a time, until done or stopped."""

    def __init__(self, sweep: Sweep, out_dir: Path, parallel: int, cluster: str | None = None,
                 resume_command: str = ""):
        if parallel < 1:
            raise ConfigError(f"--parallel must be at least 1, not {parallel}")
        if cluster and parallel > 1 and _has_router(cluster):
            raise ConfigError(f"--parallel {parallel} with {cluster}: each run would start the "
                              "cluster's router on the same endpoint; remove the router role (start "
                              "one `pbrl router` for all runs) or run one at a time")
        self.sweep = sweep
        self.out_dir = Path(out_dir)
        self.parallel = parallel
        self.cluster = cluster
        self.resume_command = resume_command
        self.stop = threading.Event()
        self.stop_requests = 0

    def launch(self, planned: PlannedRun) -> Launch:
        if self.cluster:
            return cluster_launch(self.sweep, planned, self.out_dir, self.cluster)
        return local_launch(self.sweep, planned, self.out_dir)

    def _on_signal(self, signum, frame) -> None:
        self.stop_requests += 1
        self.stop.set()

    def run(self) -> int:
        plan = self.sweep.runs()
        if self.parallel > 1 and not self.cluster and any(
                (self.sweep.config(p).get("local") or {}).get("port") for p in plan):
            raise ConfigError(f"{self.sweep.source}: local.port is set: runs in parallel would start "
                              "their routers on the same port; leave it out (a free port each)")
        launches = {p.run: self.launch(p) for p in plan}   # every run's config checked up front
        self.out_dir.mkdir(parents=True, exist_ok=True)
        lock = open(self.out_dir / LOCK_FILE, "a+")
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            lock.close()
            raise ConfigError(f"another pbrl sweep is running in {self.out_dir}: wait for it, or "
                              "give this one another --out") from None
        try:
            return self._run(plan, launches)
        finally:
            lock.close()

    def _run(self, plan: list[PlannedRun], launches: dict[str, Launch]) -> int:
        done, todo = [], []
        for planned in plan:
            run_dir = self.out_dir / planned.run
            if run_finished(run_dir):
                saved = run_dir / RUN_CONFIG_FILE
                wanted = launches[planned.run].files[RUN_CONFIG_FILE]
                if saved.exists() and yaml.safe_load(saved.read_text()) != yaml.safe_load(wanted):
                    raise ConfigError(f"{run_dir} finished with other settings than "
                                      f"{self.sweep.source} now gives it (compare its {RUN_CONFIG_FILE}): "
                                      "give this sweep another --out, or move that folder away")
                done.append(planned)
            else:
                todo.append(planned)
        write_plan(self.sweep, self.out_dir)
        total = len(plan)
        mode = f"through pbrl launch {self.cluster}" if self.cluster else "pbrl local"
        print(f"pbrl sweep {self.sweep.name}: {len(self.sweep.settings)} setting(s) x "
              f"{len(self.sweep.seeds)} seed(s) = {total} runs in {self.out_dir}, {mode}, "
              f"{self.parallel} at a time" + (f"; {len(done)} finished already, skipped" if done else ""),
              flush=True)
        previous = {sig: signal.signal(sig, self._on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
        finished, failed = list(done), []
        pending, running = deque(todo), []
        forwarded = 0
        try:
            while running or (pending and not self.stop.is_set()):
                while pending and len(running) < self.parallel and not self.stop.is_set():
                    running.append(self._start(pending.popleft(), launches))
                if self.stop.is_set() and forwarded < 1:
                    forwarded = 1
                    print(f"pbrl sweep: stopping {len(running)} running run(s) cleanly (their roles in "
                          "order, their logs finished); no new run starts", flush=True)
                    for r in running:
                        _interrupt(r.proc)
                elif self.stop_requests > forwarded and running:
                    forwarded = self.stop_requests
                    print("pbrl sweep: still stopping: "
                          + ", ".join(r.planned.run for r in running), flush=True)
                for r in list(running):
                    if r.proc.poll() is None:
                        continue
                    running.remove(r)
                    (finished if self._ended(r) else failed).append(r.planned)
                    print(f"  runs finished: {len(finished)} of {total}", flush=True)
                self.stop.wait(0.2)
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
        not_started = len(pending)
        resume = self.resume_command
        if self.stop.is_set():
            print(f"\npbrl sweep {self.sweep.name}: interrupted: {len(finished)} of {total} runs finished "
                  f"({len(failed)} stopped, {not_started} not started). Resume with: {resume}", flush=True)
            return EXIT_INTERRUPTED
        report_cmd = f"pbrl sweep report {shlex.quote(str(self.out_dir))}"
        if failed:
            print(f"\npbrl sweep {self.sweep.name}: {len(finished)} of {total} runs finished; "
                  f"{len(failed)} did not: {', '.join(p.run for p in failed)} (see their "
                  f"{RUN_OUTPUT_FILE}). The same command again reruns them: {resume}; "
                  f"the report of the finished ones: {report_cmd}", flush=True)
            return 1
        print(f"\npbrl sweep {self.sweep.name}: all {total} runs finished in {self.out_dir}; "
              f"report: {report_cmd}", flush=True)
        return 0

    def _start(self, planned: PlannedRun, launches: dict[str, Launch]) -> _Running:
        run_dir = self.out_dir / planned.run
        if run_dir.exists():
            moved = move_aside(run_dir)
            print(f"  {planned.run}: its unfinished folder moved to {moved.name}", flush=True)
        run_dir.mkdir(parents=True)
        launch = launches[planned.run]
        for name, text in launch.files.items():
            (run_dir / name).write_text(text)
        out = open(run_dir / RUN_OUTPUT_FILE, "wb")
        # its own session: a Ctrl-C at the terminal reaches only the sweep, which then hands
        # each run one SIGINT (a second one would cut short its supervisor's orderly stop)
        proc = subprocess.Popen(launch.argv, stdout=out, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, start_new_session=True,
                                env={**os.environ, "PYTHONUNBUFFERED": "1", **supervised_env()})
        out.close()
        print(f"  {planned.run}: started ({planned.setting.name}, seed {planned.seed}); "
              f"output in {run_dir / RUN_OUTPUT_FILE}", flush=True)
        return _Running(planned, proc, time.monotonic())

    def _ended(self, r: _Running) -> bool:
        """Whether the run that ended finished (its log says so), with a line saying how it ended."""
        from deploy.supervisor import log_tail

        run_dir = self.out_dir / r.planned.run
        took = f"{time.monotonic() - r.started:,.0f} s"
        try:
            curve = read_run(run_dir)
        except LogError as exc:
            curve, why = None, str(exc)
        else:
            why = "the learner did not finish"
        if curve is not None and curve.finished:
            print(f"  {r.planned.run}: finished in {took}: final eval return "
                  f"{curve.final_return:,.1f}", flush=True)
            return True
        if self.stop.is_set():
            print(f"  {r.planned.run}: stopped after {took} (exit status {r.proc.returncode})", flush=True)
            return False
        tail = log_tail(run_dir / RUN_OUTPUT_FILE, 8)
        print(f"  {r.planned.run}: FAILED after {took} (exit status {r.proc.returncode}; {why}); "
              f"last lines of {run_dir / RUN_OUTPUT_FILE}:\n"
              + "\n".join("    " + line for line in tail.splitlines()),
              flush=True)
        return False


def _interrupt(proc: subprocess.Popen) -> None:
    try:
        os.kill(proc.pid, signal.SIGINT)
    except ProcessLookupError:
        pass
