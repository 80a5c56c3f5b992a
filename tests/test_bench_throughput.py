"""bench/throughput.py, bench/scaling.py and bench/transport_security.py run at --quick and
report their figures as JSON (the figures' values are the benchmarks' business, not these
tests')."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

ENV_STEPS_KEYS = {"actors", "envs_per_actor", "cpus", "system_env_steps_per_s",
                  "bare_env_steps_per_s", "ratio", "system_cpu_s_per_1k_steps", "bare_cpu_s_per_1k_steps",
                  "cpu_ratio", "system_cores_busy", "bare_cores_busy"}
BATCHING_KEYS = {"envs", "cpus", "system_env_steps_per_s", "actor_env_steps_per_cpu_s", "bare_env_steps_per_s",
                 "speedup_vs_first", "actor_cpu_speedup_vs_first", "bare_speedup_vs_first"}
SCALING_KEYS = {"actors", "envs_per_actor", "env_steps_per_s", "env_steps_per_s_per_actor", "cores_busy",
                "cpu_s_per_1k_steps", "cpu_s_per_1k_steps_by_role", "weights_per_s", "delay_ms_median",
                "delay_ms_p90", "delay_ms_max", "delay_upper_ms_median", "delay_samples", "delay_unseen",
                "chunk_period_ms"}


def run_bench(name: str, tmp_path: Path) -> dict:
    out = tmp_path / f"{name}.json"
    proc = subprocess.run([sys.executable, f"bench/{name}.py", "--quick", "--json", str(out)], cwd=REPO,
                          capture_output=True, text=True, timeout=150)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    result = json.loads(out.read_text())
    printed = json.loads(proc.stdout.strip().splitlines()[-1])  # the last line printed is the JSON
    assert printed == result
    assert result["quick"] is True and result["machine"]
    return result


@pytest.mark.timeout(180)
def test_throughput_quick_reports_json(tmp_path):
    r = run_bench("throughput", tmp_path)
    assert r["env_steps_goal"] == 0.90 and r["batching_goal"] == 2.0
    assert "sac_update.py" in r["updates"]
    assert [row["actors"] for row in r["env_steps"]] == [1]
    assert [row["envs"] for row in r["batching"]] == [1, 4]
    for row in r["env_steps"]:
        assert ENV_STEPS_KEYS <= set(row)
        assert {"router", "learner", "actors", "other"} <= set(row["system_cores_busy"])
    for row in r["batching"]:
        assert BATCHING_KEYS <= set(row)


@pytest.mark.timeout(180)
def test_scaling_quick_reports_json(tmp_path):
    r = run_bench("scaling", tmp_path)
    assert [row["actors"] for row in r["loopback"]] == [1]
    for row in r["loopback"] + (r["netns"] or []):
        assert SCALING_KEYS <= set(row)
        assert {"router", "learner", "actors"} <= set(row["cpu_s_per_1k_steps_by_role"])
    # across two network namespaces where the machine allows it, else a reason why not
    assert (r["netns"] is not None) != bool(r["netns_skipped"])
    if r["netns"] is not None:
        assert [row["actors"] for row in r["netns"]] == [1]


@pytest.mark.timeout(120)
def test_transport_security_quick_reports_both_sides(tmp_path):
    r = run_bench("transport_security", tmp_path)
    for side in ("plain", "secure"):
        assert r[side]["messages"] > 0 and r[side]["cpu_s_per_1k_messages"] > 0
    assert r["cpu_ratio_secure_over_plain"] > 0 and r["rate_ratio_secure_over_plain"] > 0
