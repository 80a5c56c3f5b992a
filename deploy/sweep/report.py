"""``pbrl sweep report``'s statistics: every finished run's curve (pbrl/log/curves.py), per
setting over its seeds the final return, the area under the curve, the final success rate (mean,
bootstrap interval, IQM) and the labels to a return; the markdown table and the PNG curves."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from deploy.sweep.runner import read_plan
from pbrl import stats
from pbrl.log.curves import RunCurve, read_run
from pbrl.log.reader import LogError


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
