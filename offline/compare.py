"""``pbrl offline compare LOG``: the offline preference methods on one log and one label set.

Every method learns from the same logged transitions and the same accepted labels (the log's own,
or those `pbrl offline label` / `pbrl offline import labels` added), once per seed:

    iql-mlp   the MLP Bradley-Terry ensemble refit from the labels, the data set relabeled, IQL
    iql-pt    the same with the Preference Transformer as the reward model
    ipl       Inverse Preference Learning: the preferences fit through Q, no reward model
    cpl       Contrastive Preference Learning: the policy from the preferences, no reward, no RL
    cql-mlp   (on request) CQL on the MLP ensemble's reward
    iql-env   (on request) IQL on the environment's reward: what the labels could at best give

Per method it prints the true return of the learned policy (mean and a 95% bootstrap interval over
seeds), a random policy's on the same episodes, the wall time, the preference accuracy on the
held-out labels (the reward model's; IPL's implied reward's, CPL's summed log-probabilities'), and
for the methods with a reward model its accuracy on pairs of logged segments no query used (judged
by the env reward; see `pbrl offline reward`).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import dataclass, field

import numpy as np

from pbrl import stats
from pbrl.config import ConfigError, from_dict, parse_overrides
from pbrl.log.reader import LogError

# method -> (policy algo, reward: a reward model kind to refit, "env", or None for none)
METHODS = {
    "iql-mlp": ("iql", "mlp"),
    "iql-pt": ("iql", "transformer"),
    "ipl": ("ipl", None),
    "cpl": ("cpl", None),
    "cql-mlp": ("cql", "mlp"),
    "iql-env": ("iql", "env"),
}
DEFAULT_METHODS = ("iql-mlp", "iql-pt", "ipl", "cpl")


@dataclass
class MethodResult:
    method: str
    returns: list[float] = field(default_factory=list)          # per seed: the learned policy's
    random_returns: list[float] = field(default_factory=list)   # per seed: a random policy's
    seconds: list[float] = field(default_factory=list)          # per seed: refit + policy, wall
    heldout_accuracy: list[float] = field(default_factory=list)  # per seed (reward-model methods)
    judged_accuracy: list[float] = field(default_factory=list)
    test_pairs: list[int] = field(default_factory=list)          # per seed: decided test pairs judged

    def summary(self) -> dict:
        r = np.asarray(self.returns, np.float64)
        lo, hi = stats.bootstrap_ci(r) if len(r) > 1 else (math.nan, math.nan)
        return {"method": self.method, "seeds": len(r), "return_mean": float(r.mean()),
                "return_ci": [lo, hi], "random_return_mean": float(np.mean(self.random_returns)),
                "seconds_mean": float(np.mean(self.seconds)),
                "heldout_accuracy": _mean(self.heldout_accuracy),
                "judged_accuracy": _mean(self.judged_accuracy),
                "test_pairs": int(np.mean(self.test_pairs)) if self.test_pairs else None,
                "returns": self.returns, "random_returns": self.random_returns, "seconds": self.seconds,
                "heldout_accuracies": self.heldout_accuracy, "judged_accuracies": self.judged_accuracy}


def _mean(values: list[float]) -> float | None:
    return float(np.nanmean(values)) if values and not all(math.isnan(v) for v in values) else None


def run_method(path: str, method: str, seed: int, policy_values: dict, reward_values: dict,
               device: str) -> dict:
    """One method, one seed: {eval_return, random_return, seconds, heldout_accuracy, judged_accuracy}."""
    from offline.policy import OfflinePolicyConfig, train
    from offline.reward import refit, service_config

    algo, reward = METHODS[method]
    cfg = from_dict(OfflinePolicyConfig, {**policy_values, "algo": algo, "seed": seed, "device": device},
                    "offline policy")
    started = time.monotonic()
    model, heldout, judged, test_pairs = None, math.nan, math.nan, 0
    if reward not in (None, "env"):
        fitted = refit(path, service_config(path, {**reward_values, "model": reward, "seed": seed}, device))
        model, heldout, judged = fitted.model, fitted.heldout_accuracy, fitted.judged_accuracy
        test_pairs = fitted.test_decided
    out = train(path, cfg, model)
    if out.get("heldout_accuracy") is not None:     # ipl, cpl: their own preference on held-out labels
        heldout = out["heldout_accuracy"]
    return {"eval_return": float(out["eval_return"]), "random_return": float(out["random_return"]),
            "seconds": time.monotonic() - started, "heldout_accuracy": heldout, "judged_accuracy": judged,
            "test_pairs": test_pairs}


def compare(path: str, methods=DEFAULT_METHODS, seeds: int = 3, policy_values: dict | None = None,
            reward_values: dict | None = None, device: str = "auto", progress=print) -> list[MethodResult]:
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise ConfigError(f"unknown method {unknown[0]!r}: choose from {', '.join(METHODS)}")
    if seeds < 1:
        raise ConfigError(f"--seeds must be at least 1, not {seeds}")
    results = []
    for method in methods:
        res = MethodResult(method)
        for seed in range(seeds):
            one = run_method(path, method, seed, policy_values or {}, reward_values or {}, device)
            res.returns.append(one["eval_return"])
            res.random_returns.append(one["random_return"])
            res.seconds.append(one["seconds"])
            if METHODS[method][1] != "env":
                res.heldout_accuracy.append(one["heldout_accuracy"])
            if METHODS[method][1] not in (None, "env"):
                res.judged_accuracy.append(one["judged_accuracy"])
                res.test_pairs.append(one["test_pairs"])
            progress(f"  {method} seed {seed}: return {one['eval_return']:.1f} "
                     f"(random {one['random_return']:.1f}) in {one['seconds']:.0f} s")
        results.append(res)
    return results


def table(results: list[MethodResult]) -> str:
    def acc(v: float | None) -> str:
        return "-" if v is None else f"{v:.3f}"

    rows = [("method", "seeds", "return (mean [95% CI])", "random", "held-out acc", "test-pair acc", "test pairs",
             "wall s")]
    for r in results:
        s = r.summary()
        lo, hi = s["return_ci"]
        ci = f" [{lo:.1f}, {hi:.1f}]" if not math.isnan(lo) else ""
        rows.append((r.method, str(s["seeds"]), f"{s['return_mean']:.1f}{ci}", f"{s['random_return_mean']:.1f}",
                     acc(s["heldout_accuracy"]), acc(s["judged_accuracy"]),
                     "-" if s["test_pairs"] is None else f"{s['test_pairs']:,}", f"{s['seconds_mean']:.0f}"))
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(row, widths)))
                     for row in rows)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="pbrl offline compare", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("file", help="a run folder or its log file (all segments are read)")
    p.add_argument("--methods", default=",".join(DEFAULT_METHODS),
                   help=f"comma-separated, of {', '.join(METHODS)} (default {','.join(DEFAULT_METHODS)})")
    p.add_argument("--seeds", type=int, default=3, help="seeds per method (default 3)")
    p.add_argument("--updates", type=int, help="gradient updates of each policy (default 20000)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="an offline policy key for every method, e.g. batch_size=128")
    p.add_argument("--reward-set", action="append", default=[], metavar="KEY=VALUE",
                   help="a reward_service key of the refits, e.g. epochs=100")
    p.add_argument("--device", default="auto", help="auto (default), cpu, cuda or cuda:N")
    p.add_argument("--json", metavar="FILE", help="also write every seed's figures to FILE")
    args = p.parse_args(argv)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    policy_values = parse_overrides(args.set)
    if args.updates is not None:
        policy_values["updates"] = args.updates
    try:
        results = compare(args.file, methods, args.seeds, policy_values, parse_overrides(args.reward_set),
                          args.device)
    except (ConfigError, LogError) as exc:
        p.exit(2, f"pbrl offline compare: {exc}\n")
    print(table(results))
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"log": args.file, "results": [r.summary() for r in results]}, f, indent=1)
    return 0
