"""The learner's benchmarks run at their --quick size and print their figures as JSON (their
speed is BENCHMARKS.md's business, not a test's)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def run_bench(name: str, tmp_path: Path, *args: str, timeout: int = 300) -> dict:
    out = tmp_path / f"{name}.json"
    done = subprocess.run([sys.executable, str(REPO / "bench" / f"{name}.py"), "--quick", "--json", str(out), *args],
                          capture_output=True, text=True, timeout=timeout, cwd=tmp_path)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-3000:]
    return json.loads(out.read_text())


@pytest.mark.timeout(300)
def test_sac_update_benchmark_compares_with_the_cleanrl_loop(tmp_path):
    result = run_bench("sac_update", tmp_path)
    assert result["device"] == "cpu"
    assert result["cleanrl_updates_per_s_1t"] > 0 and result["pbrl_update_per_s_1t"] > 0


@pytest.mark.timeout(400)
def test_wall_time_benchmark_runs_pbrl_local_and_the_cleanrl_loop(tmp_path):
    result = run_bench("wall_time", tmp_path, "--runs-dir", str(tmp_path / "runs"), timeout=380)
    assert result["pbrl_local_wall_s_1500"] > 0 and result["cleanrl_wall_s_1500"] > 0
    assert result["pbrl_final_return_1500"] is not None  # the evaluator's final evaluation
    assert (Path(result["pbrl_run_dir_1500"]) / "log.mcap").exists()
