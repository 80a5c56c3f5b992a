"""pbrl sweep: a grid of ``pbrl local`` runs (settings × seeds), K at a time, resumable; and its report.

    pbrl sweep SWEEP.yaml [--out DIR] [--parallel K]     # runs/sweeps/<name>/<run>/ per run
    pbrl sweep SWEEP.yaml --cluster CLUSTER.yaml         # each run through pbrl launch instead
    pbrl sweep report DIR [--threshold X]                # DIR/report.md and DIR/*.png

A sweep file:

    name: acquisition                # the sweep folder runs/sweeps/<name>; letters, digits, - _ .
                                     # (default: the file's name without .yaml)
    base:                            # a `pbrl local --config` file: a local: section, role sections
      local: {env: Pendulum-v1, steps: 10000, budget: 100}
      reward_service: {epochs: 30}
    grid:                            # SECTION.KEY (as in `pbrl local --set`) -> a list of values;
      reward_service.acquisition: [disagreement, bald]      # the lists are crossed: 2 x 2 settings
      reward_service.retrain: [scratch, finetune]
    settings:                        # optional, besides the grid (or instead of it): named settings,
      sac-true-reward: {local.method: sac}                  # each a mapping of SECTION.KEY -> value
    seeds: 3                         # seeds 0, 1, 2; or a list: [0, 1, 2]. Each goes to local.seed

Each setting over the base is run once per seed. A grid setting is named by its values,
``acquisition=bald,retrain=finetune`` (the last part of each key; the whole key where two keys
end alike); a setting of ``settings:`` by its name; with neither a grid nor settings, the base
alone is the one setting, ``base``. The run id (and folder) is the setting's name with ``=`` as
``-``, ``,`` as ``_`` (and in a value, ``,`` ``:`` and any other character a run id cannot hold as
``-``, brackets dropped), then the seed: ``acquisition-bald_retrain-finetune_seed0``. The sweep
sets ``local.seed``, ``local.run`` and ``local.runs_dir`` itself: a sweep file that sets them is
refused, as is any key ``pbrl local`` would refuse (every run's config is resolved before the
first run starts).

Each run is ``python -m pbrl.cli local --config <run>/sweep-config.yaml --run <run> --runs-dir DIR``
with its output in ``<run>/stdout.txt``, runs in order of seed (every setting's seed 0 first),
``--parallel`` K at a time (default: half the cores, at least 1). ``DIR/sweep-plan.yaml`` lists
the settings and runs (``pbrl sweep report`` reads it).

Resuming: the same command again skips every run whose log shows the learner finished (its last
evaluation, the evaluator's of the learner's final policy, at the run's
``learner.total_env_steps``) and starts the others afresh, an unfinished run's folder first
moved aside to ``<run>.interrupted-N`` (nothing is deleted). A finished run whose
``sweep-config.yaml`` differs from what the sweep file now gives is refused: use another
``--out``. Ctrl-C (or SIGTERM) stops the running runs the way Ctrl-C stops ``pbrl local`` (each
run's roles in order, its log finished), starts no more, and exits with status 130, saying how
many runs finished and the command that resumes.

``--cluster CLUSTER.yaml`` runs each run through ``pbrl launch`` on the cluster file's hosts (one
at a time unless --parallel): each run gets a copy of the cluster file (``<run>/cluster.yaml``)
with the run id, the recorder writing ``<run>/log.mcap`` (so the recorder must run on this host:
a host without ssh or exec) with the run's resolved config (``<run>/config.yaml``) as the log's
metadata, and each role given its section of that config as ``--set KEY=VALUE`` arguments
(every key, so they override the role sections of the cluster file's ``config:``, which the
roles still read for its bus settings such as TLS; the evaluator gets the learner section's
evaluation keys), so a remote host needs no file from here. Actors get ``--seed`` as ``pbrl
local`` gives them. The cluster file says which roles run (an evaluator among them, or no run
has the evaluations that finish it): ``local.teachers`` and ``local.actors`` do not apply. Runs
in parallel would start its router twice on one endpoint: with --parallel above 1 the cluster
file may not have a router role (start one ``pbrl router`` for all runs; run ids keep their keys
apart).

``pbrl sweep report DIR`` reads every finished run's log (pbrl.log.reader.LogReader): the evaluator's
evaluations (``eval_return``: the true return; ``eval_success`` where the env reports success;
env steps) and the labels the reward service held at each (its acks' ``labels_total`` and its
metrics' ``labels``). Per setting, over its seeds: the final return, the area under the curve
(the trapezoid of eval return against env steps divided by the steps' range: the mean return over
the run) and the final success rate, each as mean, 95% percentile-bootstrap interval over seeds
(10,000 resamples, a fixed seed: pbrl/stats.py) and interquartile mean (rliable's); with
``--threshold X`` the labels a run had at its first evaluation with return >= X (never reached:
infinite, in the median too). It prints a markdown table, writes it to DIR/report.md, and plots
the mean curves with their 95% bands: returns_vs_steps.png, returns_vs_labels.png (settings with
labels), success_vs_steps.png (where there is a success rate).
"""

from __future__ import annotations

import argparse
import copy
import fcntl
import itertools
import math
import os
import re
import shlex
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from dataclasses import asdict, dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from pbrl import stats
from pbrl.config import ConfigError, load_yaml, merge
from pbrl.process import supervised_env

SWEEPS_DIR = Path("runs") / "sweeps"
PLAN_FILE = "sweep-plan.yaml"          # in the sweep folder: the settings and runs
RUN_CONFIG_FILE = "sweep-config.yaml"  # in a run folder: the --config its pbrl local got
RUN_OUTPUT_FILE = "stdout.txt"         # in a run folder: its pbrl local's (or launch's) output
LOCK_FILE = ".sweep.lock"
SWEEP_KEYS = ("name", "base", "grid", "settings", "seeds")
SET_BY_SWEEP = {"seed": "seeds:", "run": "the run id", "runs_dir": "--out"}   # local.<key> -> who sets it
EXIT_INTERRUPTED = 130
_NAME_CHARS = re.compile(r"[A-Za-z0-9_.-]+")


# -- the sweep file


@dataclass
class Setting:
    name: str                 # readable: acquisition=bald,retrain=finetune, or the settings: name
    slug: str                 # its part of the run ids: acquisition-bald_retrain-finetune
    overrides: dict           # SECTION.KEY -> value, over the base


@dataclass
class PlannedRun:
    run: str                  # run id and folder name
    setting: Setting
    seed: int


@dataclass
class Sweep:
    name: str
    base: dict                # local: and role sections
    settings: list[Setting]
    seeds: list[int]
    source: str = ""          # the sweep file, for messages

    def runs(self) -> list[PlannedRun]:
        """Seed by seed, so a sweep stopped early has every setting's first seeds."""
        return [PlannedRun(f"{s.slug}_seed{seed}", s, seed) for seed in self.seeds for s in self.settings]

    def config(self, planned: PlannedRun) -> dict:
        """The --config file of one run: the base, the setting's keys over it, the seed."""
        where = f"{self.source}: setting {planned.setting.name}"
        values = merge(self.base, nest(planned.setting.overrides, where))
        return merge(values, {"local": {"seed": planned.seed}})


def load_sweep(path: str | Path) -> Sweep:
    path = Path(path)
    return sweep_from_dict(load_yaml(path), str(path), default_name=path.stem)


def _sections() -> set[str]:
    from deploy.roles import config_sections

    return {"local", *config_sections()}


def show(value: Any) -> str:
    """A value as a setting's name shows it: YAML-like, without spaces."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if value is None:
        return "null"
    if isinstance(value, (list, tuple)):
        return "[" + ",".join(show(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ",".join(f"{k}:{show(v)}" for k, v in value.items()) + "}"
    return str(value)


def _slug_value(value: Any) -> str:
    text = re.sub(r"[\[\]{}\s]", "", show(value)).replace(",", "-").replace(":", "-")
    return re.sub(r"[^A-Za-z0-9_.-]", "-", text)


def _check_key(key: Any, where: str, sections: set[str]) -> str:
    if not isinstance(key, str) or "." not in key or not all(key.split(".")):
        raise ConfigError(f"{where}: key {key!r} must be SECTION.KEY as in pbrl local --set, "
                          "e.g. reward_service.acquisition or learner.sac.lr")
    section, rest = key.split(".", 1)
    if section not in sections:
        raise ConfigError(f"{where}: key {key!r}: no section {section!r}; the sections are "
                          f"{', '.join(sorted(sections))}")
    if section == "local" and rest in SET_BY_SWEEP:
        raise ConfigError(f"{where}: key {key!r} is set by the sweep ({SET_BY_SWEEP[rest]}): "
                          "leave it out")
    return key


def nest(dotted: dict, where: str) -> dict:
    """``{"learner.sac.lr": 1e-3}`` -> ``{"learner": {"sac": {"lr": 1e-3}}}``; a mapping value and
    keys inside it merge."""
    out: dict = {}
    for key, value in dotted.items():
        parts = key.split(".")
        node = out
        for i, part in enumerate(parts[:-1]):
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"{where}: {key!r} goes inside {'.'.join(parts[:i + 1])!r}, "
                                  "which is set to a value too")
        old, value = node.get(parts[-1]), copy.deepcopy(value)
        if isinstance(old, dict) and isinstance(value, dict):
            node[parts[-1]] = merge(old, value)
        elif parts[-1] in node:
            raise ConfigError(f"{where}: {key!r} is set and so are keys inside it: give one or the other")
        else:
            node[parts[-1]] = value
    return out


def _grid_settings(grid: Any, where: str, sections: set[str]) -> list[Setting]:
    if not isinstance(grid, dict) or not grid:
        raise ConfigError(f"{where}: grid must be a mapping of SECTION.KEY to a list of values, e.g. "
                          "grid: {reward_service.acquisition: [disagreement, bald]}")
    for key, values in grid.items():
        _check_key(key, f"{where}: grid", sections)
        if not isinstance(values, list) or not values:
            raise ConfigError(f"{where}: grid.{key} must be a non-empty list of values, e.g. "
                              f"[{show(values)}], not {values!r}")
    keys = list(grid)
    last = [k.rsplit(".", 1)[-1] for k in keys]
    shown = [short if last.count(short) == 1 else key for key, short in zip(keys, last)]
    settings = []
    for combo in itertools.product(*(grid[k] for k in keys)):
        name = ",".join(f"{s}={show(v)}" for s, v in zip(shown, combo))
        slug = "_".join(f"{s}-{_slug_value(v)}" for s, v in zip(shown, combo))
        settings.append(Setting(name, slug, dict(zip(keys, combo))))
    return settings


def _named_settings(named: Any, where: str, sections: set[str]) -> list[Setting]:
    if not isinstance(named, dict) or not named:
        raise ConfigError(f"{where}: settings must be a mapping of names to overrides, e.g. "
                          "settings: {sac-true-reward: {local.method: sac}}")
    settings = []
    for name, overrides in named.items():
        if not isinstance(name, str) or not _NAME_CHARS.fullmatch(name):
            raise ConfigError(f"{where}: settings: name {name!r} must use only letters, digits, "
                              "'-', '_' and '.' (it is part of the run ids)")
        overrides = {} if overrides is None else overrides
        if not isinstance(overrides, dict):
            raise ConfigError(f"{where}: settings.{name} must be a mapping of SECTION.KEY to a value, "
                              f"e.g. {{local.method: sac}}, not {overrides!r}")
        for key in overrides:
            _check_key(key, f"{where}: settings.{name}", sections)
        settings.append(Setting(name, name, dict(overrides)))
    return settings


def _seeds(seeds: Any, where: str) -> list[int]:
    hint = "give a count (seeds: 3, for seeds 0, 1, 2) or a list (seeds: [0, 1, 2])"
    if seeds is None:
        raise ConfigError(f"{where}: no seeds: {hint}")
    if isinstance(seeds, int) and not isinstance(seeds, bool):
        if seeds < 1:
            raise ConfigError(f"{where}: seeds must be at least 1, not {seeds}: {hint}")
        return list(range(seeds))
    if (not isinstance(seeds, list) or not seeds
            or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in seeds)):
        raise ConfigError(f"{where}: seeds {seeds!r}: {hint}, of non-negative integers")
    if len(set(seeds)) != len(seeds):
        raise ConfigError(f"{where}: seeds {seeds!r} repeat a seed: list each once")
    return list(seeds)


def sweep_from_dict(values: dict, where: str, default_name: str = "") -> Sweep:
    """A sweep from a sweep file's mapping; ``where`` names the file in errors."""
    if not isinstance(values, dict):
        raise ConfigError(f"{where}: a sweep file is a mapping with the keys {', '.join(SWEEP_KEYS)}")
    unknown = sorted(set(values) - set(SWEEP_KEYS))
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {', '.join(map(str, unknown))}; a sweep file has "
                          f"{', '.join(SWEEP_KEYS)} (role settings go under base:)")
    name = values.get("name", default_name)
    if not isinstance(name, str) or not _NAME_CHARS.fullmatch(name):
        raise ConfigError(f"{where}: name {name!r} must be letters, digits, '-', '_' and '.' "
                          "(it names the sweep folder)")
    sections = _sections()
    base = values.get("base") or {}
    if not isinstance(base, dict):
        raise ConfigError(f"{where}: base must be a mapping of sections (local:, learner:, ...), "
                          f"like a pbrl local --config file, not {base!r}")
    for section, body in base.items():
        if section not in sections:
            raise ConfigError(f"{where}: base.{section}: no such section; the sections are "
                              f"{', '.join(sorted(sections))}")
        if not isinstance(body, dict):
            raise ConfigError(f"{where}: base.{section} must be a mapping of keys, not {body!r}")
    for key in SET_BY_SWEEP:
        if key in (base.get("local") or {}):
            raise ConfigError(f"{where}: base.local.{key} is set by the sweep ({SET_BY_SWEEP[key]}): "
                              "leave it out")
    settings = []
    if "grid" in values:
        settings += _grid_settings(values["grid"], where, sections)
    if "settings" in values:
        settings += _named_settings(values["settings"], where, sections)
    if not settings:
        settings = [Setting("base", "base", {})]
    sweep = Sweep(name, base, settings, _seeds(values.get("seeds"), where), where)
    seen: dict[str, str] = {}
    for planned in sweep.runs():
        if planned.run in seen and seen[planned.run] != planned.setting.name:
            raise ConfigError(f"{where}: settings {seen[planned.run]!r} and {planned.setting.name!r} "
                              f"make the same run id {planned.run!r}: give one a name under settings:")
        seen[planned.run] = planned.setting.name
    names = [s.name for s in settings]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise ConfigError(f"{where}: setting(s) {', '.join(twice)} appear twice: each setting once")
    return sweep


def resolve_run(sweep: Sweep, planned: PlannedRun, out_dir: Path):
    """The LocalConfig and role sections ``pbrl local`` will resolve for a run (so a bad key stops
    the sweep before any run starts)."""
    from deploy.local import resolve

    try:
        return resolve(sweep.config(planned), {}, {"run": planned.run, "runs_dir": str(out_dir)})
    except ConfigError as exc:
        raise ConfigError(f"{sweep.source}: setting {planned.setting.name!r}, seed {planned.seed}: "
                          f"{exc}") from None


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


# -- what a run's log holds


@dataclass
class RunCurve:
    """A run's evaluations from its log, one per distinct env-step count, in order."""

    total_env_steps: int                 # the learner's target (learner.total_env_steps)
    steps: list[int] = field(default_factory=list)
    returns: list[float] = field(default_factory=list)      # eval_return: the true reward
    labels: list[int] = field(default_factory=list)         # labels the service held then
    success: list[float | None] = field(default_factory=list)

    @property
    def finished(self) -> bool:
        """The learner took its steps: its last evaluation is at the run's total (the evaluator
        evaluates the learner's final policy; a learner stopped early publishes none)."""
        return bool(self.steps) and self.steps[-1] >= self.total_env_steps > 0

    @property
    def final_return(self) -> float:
        return self.returns[-1]

    @property
    def final_success(self) -> float | None:
        return self.success[-1] if self.success else None

    def auc(self) -> float:
        """The mean eval return over the run: the trapezoid against env steps over the steps'
        range (one evaluation: its return)."""
        span = self.steps[-1] - self.steps[0] if self.steps else 0
        if span <= 0:
            return self.returns[-1]
        return float(np.trapezoid(self.returns, self.steps) / span)

    def labels_to_reach(self, threshold: float) -> float:
        """Labels held at the first evaluation whose return is >= ``threshold``; inf if none is."""
        for value, labels in zip(self.returns, self.labels):
            if value >= threshold:
                return float(labels)
        return math.inf


def _total_env_steps(config: dict | None, run_dir: Path) -> int:
    if not config and (run_dir / "config.yaml").exists():   # a log recorded without --run-config
        config = load_yaml(run_dir / "config.yaml")
    try:
        return int(config["learner"]["total_env_steps"])
    except (KeyError, TypeError, ValueError):
        from pbrl.log.reader import LogError

        raise LogError(f"{run_dir}: neither the log's config nor config.yaml gives "
                       "learner.total_env_steps: cannot tell whether the learner finished") from None


def read_run(run_dir: str | Path) -> RunCurve:
    """The evaluations in a run's log (all segments; the evaluator's, or the learner's own), each with the labels the reward
    service held when it was logged. Raises pbrl.log.reader.LogError for a log that cannot be read
    (missing, or a segment whose recorder was killed)."""
    from pbrl.log.reader import LogReader

    run_dir = Path(run_dir)
    labels = 0
    evals: dict[int, tuple[float, int, float | None]] = {}
    with LogReader(run_dir) as log:
        total = _total_env_steps(log.summary().config, run_dir)
        for m in log.messages(["metrics/*", "acks/*"]):
            if m.msg is None:
                continue
            if m.topic.split("/")[2] == "acks":
                labels = max(labels, int(m.msg.labels_total))
                continue
            values = m.msg.values
            if m.msg.role == "reward-service" and "labels" in values:
                labels = max(labels, int(values["labels"]))
            elif m.msg.role in ("evaluator", "learner") and "eval_env_steps" in values and "eval_return" in values:
                steps = int(values["eval_env_steps"])
                if steps not in evals:  # every later metrics message repeats the last evaluation
                    success = float(values["eval_success"]) if "eval_success" in values else None
                    evals[steps] = (float(values["eval_return"]), labels, success)
    curve = RunCurve(total)
    for steps in sorted(evals):
        value, held, success = evals[steps]
        curve.steps.append(steps)
        curve.returns.append(value)
        curve.labels.append(held)
        curve.success.append(success)
    return curve


def run_finished(run_dir: Path) -> bool:
    from pbrl.log.reader import LogError

    if not (run_dir / "log.mcap").exists():
        return False
    try:
        return read_run(run_dir).finished
    except LogError:
        return False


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
                args = _replace_flag(args, "--out", str(run_dir / "log.mcap"))
                args = _replace_flag(args, "--run-config", str(run_dir / "config.yaml"))
            elif role == "reward-service" and not (host.ssh or host.exec) \
                    and "--state-dir" not in args:
                args += ["--state-dir", str(run_dir / "state" / "reward-service")]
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
                seed = sections["actor"]["seed"] * 1000 + local.seed * 100 + actors
                args = _replace_flag(args, "--seed", str(seed))
                actors += 1
            entries.append({**entry, "args": args})
        hosts[host_name] = {**host_values, "roles": entries}
    if sections["learner"]["reward"] == "model" and not {"reward-service", "labeler"} <= roles_seen:
        raise ConfigError(f"{sweep.source}: setting {planned.setting.name!r} learns the reward from "
                          f"labels, but {where} has no " + " and no ".join(
                              r for r in ("reward-service", "labeler") if r not in roles_seen) + " role")
    generated = {**values, "run": planned.run, "hosts": hosts}
    children(from_dict(ClusterConfig, generated, where), where)   # the same checks pbrl launch makes
    config = {"mode": "client", "connect": [generated.get("connect", ClusterConfig.connect)],
              "local": asdict(local), **sections}
    return Launch([python, "-m", "pbrl.cli", "launch", str(run_dir / "cluster.yaml"), "--run", planned.run,
                   "--out", str(run_dir)],
                  {"cluster.yaml": yaml.safe_dump(generated, sort_keys=False),
                   "config.yaml": yaml.safe_dump(config, sort_keys=False),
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
        from pbrl.log.reader import LogError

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


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    p = argparse.ArgumentParser(prog="pbrl sweep", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("sweep", help="the sweep file (YAML); `pbrl sweep report DIR` reports on a sweep")
    p.add_argument("--out", help=f"the sweep folder (default {SWEEPS_DIR}/<name>)")
    p.add_argument("--parallel", type=int,
                   help=f"runs at a time (default: half the cores, here {default_parallel()}; "
                        "with --cluster 1)")
    p.add_argument("--cluster", metavar="CLUSTER.yaml",
                   help="run each run through pbrl launch on this cluster file's hosts")
    args = p.parse_args(argv)
    sweep = load_sweep(args.sweep)
    out_dir = Path(args.out) if args.out else SWEEPS_DIR / sweep.name
    parallel = args.parallel or (1 if args.cluster else default_parallel())
    resume = shlex.join(["pbrl", "sweep", *argv])
    return SweepRunner(sweep, out_dir, parallel, args.cluster, resume).run()


# -- the report


@dataclass
class Summary:
    """A statistic of one setting over its seeds."""

    values: list[float]
    mean: float
    ci: tuple[float, float]
    iqm: float

    @classmethod
    def of(cls, values: list[float], resamples: int, seed: int) -> "Summary":
        return cls(list(values), float(stats.mean(values)),
                   stats.bootstrap_ci(values, stats.mean, resamples=resamples, seed=seed),
                   float(stats.iqm(values)))


@dataclass
class SettingReport:
    name: str
    runs: list[str]                         # the finished runs' ids, in seed order
    seeds: list[int]
    missing: list[str]                      # planned runs without a finished log: "run (why)"
    curves: list[RunCurve]
    final_return: Summary | None = None
    auc: Summary | None = None
    final_success: Summary | None = None
    labels_to_threshold: list[float] = field(default_factory=list)   # per seed; inf: never reached

    @property
    def median_labels_to_threshold(self) -> float:
        return float(np.median(self.labels_to_threshold)) if self.labels_to_threshold else math.nan


@dataclass
class SweepReport:
    name: str
    settings: list[SettingReport]
    threshold: float | None
    markdown: str = ""
    files: list[Path] = field(default_factory=list)


def collect(sweep_dir: Path, threshold: float | None = None, resamples: int = stats.DEFAULT_RESAMPLES,
            seed: int = stats.DEFAULT_SEED) -> SweepReport:
    from pbrl.log.reader import LogError

    sweep_dir = Path(sweep_dir)
    plan = read_plan(sweep_dir)
    settings: dict[str, SettingReport] = {
        s["name"]: SettingReport(s["name"], [], [], [], []) for s in plan["settings"]}
    for entry in plan["runs"]:
        setting = settings[entry["setting"]]
        run_dir = sweep_dir / entry["run"]
        try:
            curve = read_run(run_dir)
        except LogError as exc:
            setting.missing.append(f"{entry['run']} ({'not run' if not run_dir.exists() else exc})")
            continue
        if not curve.finished:
            setting.missing.append(f"{entry['run']} (unfinished: {curve.steps[-1] if curve.steps else 0:,} "
                                   f"of {curve.total_env_steps:,} env steps evaluated)")
            continue
        setting.runs.append(entry["run"])
        setting.seeds.append(int(entry["seed"]))
        setting.curves.append(curve)
    for s in settings.values():
        if not s.curves:
            continue
        s.final_return = Summary.of([c.final_return for c in s.curves], resamples, seed)
        s.auc = Summary.of([c.auc() for c in s.curves], resamples, seed)
        successes = [c.final_success for c in s.curves]
        if all(v is not None for v in successes):
            s.final_success = Summary.of(successes, resamples, seed)
        if threshold is not None:
            s.labels_to_threshold = [c.labels_to_reach(threshold) for c in s.curves]
    return SweepReport(plan.get("name", sweep_dir.name), list(settings.values()), threshold)


def _num(value: float, spec: str = ",.1f") -> str:
    return "–" if value is None or not math.isfinite(value) else format(value, spec)


def _labels(value: float) -> str:
    return "not reached" if math.isinf(value) else f"{value:,.0f}"


def markdown(report: SweepReport, confidence: float = stats.DEFAULT_CONFIDENCE) -> str:
    pct = f"{confidence:.0%}"
    lines = [f"# Sweep {report.name}", ""]
    tables = [("Final eval return (true reward)", "final_return", ",.1f"),
              ("Area under the curve (mean eval return over env steps)", "auc", ",.1f")]
    if any(s.final_success for s in report.settings):
        tables.append(("Final success rate", "final_success", ".2f"))
    for title, attr, spec in tables:
        lines += [f"## {title}", "", f"| setting | seeds | mean | {pct} CI | IQM |",
                  "| --- | --- | --- | --- | --- |"]
        for s in report.settings:
            summary: Summary | None = getattr(s, attr)
            if summary is None:
                lines.append(f"| {s.name} | {len(s.curves)} | – | – | – |")
                continue
            low, high = summary.ci
            lines.append(f"| {s.name} | {len(s.curves)} | {_num(summary.mean, spec)} | "
                         f"[{_num(low, spec)}, {_num(high, spec)}] | {_num(summary.iqm, spec)} |")
        lines.append("")
    if report.threshold is not None:
        lines += [f"## Labels to reach eval return ≥ {report.threshold:g}", "",
                  "| setting | seeds | reached | median | per seed |", "| --- | --- | --- | --- | --- |"]
        for s in report.settings:
            reached = sum(math.isfinite(v) for v in s.labels_to_threshold)
            per_seed = ", ".join(f"seed {seed}: {_labels(v)}"
                                 for seed, v in zip(s.seeds, s.labels_to_threshold)) or "–"
            median = _labels(s.median_labels_to_threshold) if s.labels_to_threshold else "–"
            lines.append(f"| {s.name} | {len(s.curves)} | {reached}/{len(s.curves)} | {median} | {per_seed} |")
        lines.append("")
    missing = [m for s in report.settings for m in s.missing]
    lines.append(f"Over seeds: mean, {pct} percentile-bootstrap interval of the mean "
                 f"(resampling seeds) and interquartile mean (rliable's: the middle half after "
                 "cutting a quarter of the seeds, rounded down, from each end).")
    if missing:
        lines += ["", f"Left out ({len(missing)} run(s) without a finished log):", ""]
        lines += [f"- {m}" for m in missing]
    return "\n".join(lines) + "\n"


def _on_grid(curve_x: list, curve_y: list, grid: np.ndarray, step: bool) -> np.ndarray:
    x, y = np.asarray(curve_x, float), np.asarray(curve_y, float)
    if step:   # the return of the last evaluation at or before each grid point
        return y[np.clip(np.searchsorted(x, grid, side="right") - 1, 0, len(y) - 1)]
    return np.interp(grid, x, y)


def plot(report: SweepReport, sweep_dir: Path, resamples: int, seed: int) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [("returns_vs_steps.png", "env steps", "eval return (true reward)", "steps", "returns", False),
              ("returns_vs_labels.png", "labels", "eval return (true reward)", "labels", "returns", True)]
    if any(s.final_success for s in report.settings):
        panels.append(("success_vs_steps.png", "env steps", "success rate", "steps", "success", False))
    files = []
    for name, xlabel, ylabel, x_attr, y_attr, step in panels:
        fig, ax = plt.subplots(figsize=(7.5, 4.5), dpi=110)
        drawn = 0
        for s in report.settings:
            curves = [c for c in s.curves if len(getattr(c, x_attr)) and None not in getattr(c, y_attr)]
            if not curves or (x_attr == "labels" and max(c.labels[-1] for c in curves) == 0):
                continue  # no labels in this setting (the true reward): nothing to plot against
            xs = [getattr(c, x_attr) for c in curves]
            grid = np.linspace(max(x[0] for x in xs), min(x[-1] for x in xs), 100)
            ys = np.stack([_on_grid(x, getattr(c, y_attr), grid, step) for x, c in zip(xs, curves)])
            low, high = stats.bootstrap_band(ys, resamples=resamples, seed=seed)
            (line,) = ax.plot(grid, ys.mean(axis=0), label=f"{s.name} ({len(curves)} seeds)")
            ax.fill_between(grid, low, high, color=line.get_color(), alpha=0.2, linewidth=0)
            drawn += 1
        if not drawn:
            plt.close(fig)
            continue
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.set_title(f"sweep {report.name}: mean over seeds, 95% bootstrap band")
        ax.grid(alpha=0.3)
        ax.legend(fontsize="small")
        fig.tight_layout()
        fig.savefig(sweep_dir / name)
        plt.close(fig)
        files.append(sweep_dir / name)
    return files


def report(sweep_dir: str | Path, threshold: float | None = None, resamples: int = stats.DEFAULT_RESAMPLES,
           seed: int = stats.DEFAULT_SEED) -> SweepReport:
    """Collect, write DIR/report.md and the plots; returns the report (``markdown``, ``files``)."""
    sweep_dir = Path(sweep_dir)
    result = collect(sweep_dir, threshold, resamples, seed)
    result.markdown = markdown(result)
    (sweep_dir / "report.md").write_text(result.markdown)
    result.files = [sweep_dir / "report.md", *plot(result, sweep_dir, resamples, seed)]
    return result


def report_main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="pbrl sweep report",
                                description="Per setting over seeds: final return, area under the "
                                            "curve, success rate (mean, bootstrap CI, IQM), labels "
                                            "to a return; a markdown table and PNG curves.")
    p.add_argument("dir", help=f"the sweep folder (the one holding {PLAN_FILE})")
    p.add_argument("--threshold", type=float, metavar="X",
                   help="also report the labels each run had when it first evaluated at >= X")
    p.add_argument("--resamples", type=int, default=stats.DEFAULT_RESAMPLES,
                   help=f"bootstrap resamples (default {stats.DEFAULT_RESAMPLES:,})")
    p.add_argument("--seed", type=int, default=stats.DEFAULT_SEED, help="the bootstrap's rng seed (default 0)")
    args = p.parse_args(argv)
    if args.resamples < 1:
        raise ConfigError(f"--resamples must be at least 1, not {args.resamples}")
    result = report(args.dir, args.threshold, args.resamples, args.seed)
    print(result.markdown)
    print("written: " + ", ".join(str(f) for f in result.files))
    return 0


if __name__ == "__main__":
    sys.exit(main())
