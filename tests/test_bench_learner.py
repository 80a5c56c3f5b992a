"""bench/sac_update.py runs at its --quick size and reports both sides' update rates (their speed
is BENCHMARKS.md's business, not a test's). bench/wall_time.py has no such test: its pbrl local
run is what tests/test_local.py runs, and its CleanRL loop is the benchmark's reference only."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def run_bench(name: str, tmp_path: Path) -> dict:
    out = tmp_path / f"{name}.json"
    done = subprocess.run([sys.executable, str(REPO / "bench" / f"{name}.py"), "--quick", "--json", str(out)],
                          capture_output=True, text=True, timeout=280, cwd=tmp_path)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-3000:]
    return json.loads(out.read_text())


@pytest.mark.timeout(300)
def test_sac_update_benchmark_compares_with_the_cleanrl_loop(tmp_path):
    result = run_bench("sac_update", tmp_path)
    assert result["device"] == "cpu"
    assert result["cleanrl_updates_per_s_1t"] > 0 and result["pbrl_update_per_s_1t"] > 0
