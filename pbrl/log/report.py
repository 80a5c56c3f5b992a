"""Plots and a text summary of a run from its log: ``pbrl report FILE [--out DIR]``.

Writes, from the evaluator's (or, with ``evaluate_in_loop``, the learner's) and the reward
service's metrics and the labels in the log:

- returns_vs_steps.png    true (and r̂'s) evaluation return against env steps
- returns_vs_labels.png   the same against labels given
- accuracy_vs_labels.png  reward-model held-out accuracy and r̂/env-reward agreement against labels
- labels_timeline.png     labels over time, one line per labeler
- summary.txt             the text printed
"""

from __future__ import annotations

import argparse
import math
from collections import defaultdict
from pathlib import Path

from pbrl.bus import topics as T
from pbrl.bus.schema import Label
from pbrl.log.reader import LogReader


def collect(path: str) -> dict:
    evals: dict[int, dict] = {}
    service: list[tuple[int, dict]] = []
    labels_by: dict[str, list[int]] = defaultdict(list)
    labels_now = 0
    start_ns = None
    with LogReader(path) as log:
        summary = log.summary()
        for m in log.messages([T.METRICS_ALL, T.LABELS_ALL]):
            start_ns = m.log_time_ns if start_ns is None else start_ns
            if isinstance(m.msg, Label):
                labels_by[m.msg.labeler_id or m.topic.rsplit("/", 1)[-1]].append(m.log_time_ns)
                continue
            values = dict(m.msg.values)
            if m.msg.role == "reward-service":
                labels_now = int(values.get("labels", labels_now))
                service.append((labels_now, values))
            elif m.msg.role in ("evaluator", "learner") and "eval_env_steps" in values:
                steps = int(values["eval_env_steps"])
                evals.setdefault(steps, {"steps": steps, "true": values["eval_return"],
                                         "predicted": values.get("eval_predicted_return", math.nan),
                                         "labels": labels_now})
    return {"summary": summary, "evals": [evals[k] for k in sorted(evals)], "service": service,
            "labels_by": dict(labels_by), "start_ns": start_ns or summary.start_ns}


def _plot(path: Path, xlabel: str, ylabel: str, title: str, series) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2), dpi=110)
    drawn = False
    for label, xs, ys, style in series:
        points = [(x, y) for x, y in zip(xs, ys) if y is not None and math.isfinite(y)]
        if points:
            ax.plot(*zip(*points), style, label=label)
            drawn = True
    if not drawn:
        ax.text(0.5, 0.5, "no data in this log", ha="center", va="center", transform=ax.transAxes)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    if drawn:
        ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def report(path: str, out_dir: str) -> tuple[list[Path], str]:
    data = collect(path)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    evals, service, s = data["evals"], data["service"], data["summary"]
    steps = [e["steps"] for e in evals]
    true = [e["true"] for e in evals]
    predicted = [e["predicted"] for e in evals]
    labels = [e["labels"] for e in evals]
    files = [out / "returns_vs_steps.png", out / "returns_vs_labels.png",
             out / "accuracy_vs_labels.png", out / "labels_timeline.png"]
    _plot(files[0], "env steps", "evaluation return", f"run {s.run_id}: return against env steps",
          [("true reward", steps, true, "o-"), ("r̂ (predicted)", steps, predicted, "s--")])
    _plot(files[1], "labels", "evaluation return", f"run {s.run_id}: return against labels",
          [("true reward", labels, true, "o-"), ("r̂ (predicted)", labels, predicted, "s--")])
    _plot(files[2], "labels", "", f"run {s.run_id}: reward model",
          [("held-out accuracy", [n for n, _ in service], [v.get("heldout_accuracy") for _, v in service], "-"),
           ("agreement with env reward (r)", [n for n, _ in service],
            [v.get("env_reward_agreement") for _, v in service], "-")])
    t0 = data["start_ns"]
    _plot(files[3], "seconds since the log's start", "labels", f"run {s.run_id}: labels by labeler",
          [(who, [(t - t0) / 1e9 for t in times], list(range(1, len(times) + 1)), "-")
           for who, times in sorted(data["labels_by"].items())])

    lines = [f"run {s.run_id}: {s.message_count:,} messages over {(s.end_ns - s.start_ns) / 1e9:,.0f} s "
             f"({s.size_bytes / 1e6:.1f} MB)"]
    if evals:
        best = max(evals, key=lambda e: e["true"])
        lines.append(f"evaluations: {len(evals)}; first {evals[0]['true']:,.1f} at {evals[0]['steps']:,} "
                     f"steps, last {evals[-1]['true']:,.1f} at {evals[-1]['steps']:,}, best {best['true']:,.1f} "
                     f"at {best['steps']:,}")
    else:
        lines.append("evaluations: none in this log")
    if service:
        last = service[-1][1]
        lines.append(f"labels: {int(last.get('labels', 0)):,} (skipped {int(last.get('skipped', 0))}, "
                     f"refused {int(last.get('refused', 0))}); reward model v{int(last.get('model_version', 0))}: "
                     f"held-out accuracy {last.get('heldout_accuracy', math.nan):.3f}, "
                     f"agreement with the env reward {last.get('env_reward_agreement', math.nan):.3f}")
    for who, times in sorted(data["labels_by"].items()):
        lines.append(f"  {who}: {len(times):,} labels")
    text = "\n".join(lines)
    (out / "summary.txt").write_text(text + "\n")
    return files, text


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="pbrl report", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("file", help="a run folder or its log file (all segments are read)")
    p.add_argument("--out", help="directory for the plots (default RUN_DIR/report, or FILE without "
                                 ".mcap + -report)")
    args = p.parse_args(argv)
    path = Path(args.file)
    default = path / "report" if path.is_dir() else path.with_name(path.stem + "-report")
    files, text = report(args.file, args.out or str(default))
    print(text)
    print("plots: " + ", ".join(str(f) for f in files))
    return 0
