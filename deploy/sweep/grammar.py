"""The sweep file (deploy/sweep/main.py says its keys): parsing and checking it, its settings
(the grid's crossed values and the named ones) times its seeds as the planned runs, and each
run's ``pbrl local --config`` values, resolved as ``pbrl local`` resolves them."""

from __future__ import annotations

import copy
import itertools
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pbrl.config import ConfigError, load_yaml, merge

SWEEP_KEYS = ("name", "base", "grid", "settings", "seeds")
SET_BY_SWEEP = {"seed": "seeds:", "run": "the run id", "runs_dir": "--out"}   # local.<key> -> who sets it
_NAME_CHARS = re.compile(r"[A-Za-z0-9_.-]+")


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
