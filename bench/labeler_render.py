"""Labeling page latency: a query's arrival to both clips being ready in the page, at 240x240.

    python bench/labeler_render.py [--queries 12] [--horizon 50] [--think 1.5] [--json PATH]

Starts a router, the test query server (HalfCheetah-v5 segments of H steps), a human labeler and
headless Chromium (Debian's /usr/bin/chromium through playwright), and answers every query with →.

- arrival → ready (prefetch 0): the labeler pulls a query only when the page asks for one, so this
  is the whole pipeline: the pull returns, both clips are rendered (2·H frames) and JPEG-encoded,
  the page fetches and decodes them. Median over the queries after the first (the first one also
  creates the GL context and the env).
- the person's wait (prefetch 1, answering after ``--think`` seconds): from an answer to the next
  pair being ready on screen, when the next query was rendered in the background meanwhile.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path[:1] = [str(REPO)]  # the repository root, not bench/ (see bench/_common.py)

from bench._common import free_port, machine  # noqa: E402

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]


class Stack:
    """Router, query server and human labeler as processes, stopped by PID on exit."""

    def __init__(self, log_dir: Path):
        self.log_dir = log_dir
        self.procs: list[subprocess.Popen] = []

    def start(self, name: str, *args: str) -> subprocess.Popen:
        log = open(self.log_dir / f"{name}.out", "wb")
        p = subprocess.Popen([sys.executable, *args], stdout=log, stderr=subprocess.STDOUT, cwd=REPO,
                             start_new_session=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        p.name = name  # type: ignore[attr-defined]
        self.procs.append(p)
        return p

    def output(self, p) -> str:
        return (self.log_dir / f"{p.name}.out").read_text(errors="replace")

    def wait_for(self, p, pattern: str, timeout: float = 60) -> re.Match:
        deadline = time.monotonic() + timeout
        while True:
            m = re.search(pattern, self.output(p))
            if m:
                return m
            if p.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"{p.name} never printed {pattern!r}:\n{self.output(p)[-2000:]}")
            time.sleep(0.05)

    def stop(self) -> None:
        for p in reversed(self.procs):
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    os.killpg(p.pid, signal.SIGKILL)
                    p.wait(5)
        self.procs.clear()


def session(context, log_dir: Path, queries: int, horizon: int, prefetch: int, think: float) -> list[dict]:
    """Label every query of a fresh query server; returns the page's timings."""
    stack = Stack(log_dir)
    run = f"bench{os.getpid()}p{prefetch}"
    router = f"tcp/127.0.0.1:{free_port()}"
    try:
        stack.wait_for(stack.start("router", "-m", "pbrl.cli", "router", "--listen", router), "listening")
        server = stack.start("query_server", "tests/procs/query_server.py", "--run", run,
                             "--connect", router, "--queries", str(queries), "--horizon", str(horizon))
        stack.wait_for(server, "ready")
        web = stack.start("web", "-m", "pbrl.cli", "labeler", "--run", run, "--connect", router,
                          "--teacher", "human", "--id", "web", "--port", "0",
                          "--set", f"prefetch={prefetch}", "--set", "width=240", "--set", "height=240")
        port = stack.wait_for(web, r"labeling page on http://127.0.0.1:(\d+)/").group(1)
        page = context.new_page()
        page.goto(f"http://127.0.0.1:{port}/")
        page.fill("#name", "bench")
        page.click("#join button[type=submit]")
        for i in range(queries):
            page.wait_for_function(f"window.pbrl.timings.length > {i} && window.pbrl.current !== null",
                                   timeout=60_000)
            time.sleep(think)
            page.keyboard.press("ArrowRight")
        page.wait_for_function("document.getElementById('status').textContent.length > 0")
        timings = page.evaluate("window.pbrl.timings")
        page.close()
        return timings
    finally:
        stack.stop()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--queries", type=int, default=12)
    parser.add_argument("--horizon", type=int, default=50, help="segment length H (frames per clip)")
    parser.add_argument("--think", type=float, default=1.5, help="the simulated person's seconds per answer")
    parser.add_argument("--json", help="write the figures to this file")
    args = parser.parse_args()
    if not os.path.exists(CHROMIUM):
        print(f"{CHROMIUM} is missing: apt-get install chromium", file=sys.stderr)
        return 2
    from playwright.sync_api import sync_playwright

    with tempfile.TemporaryDirectory() as tmp, sync_playwright() as p:
        context = p.chromium.launch_persistent_context(
            str(Path(tmp) / "profile"), executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS,
            bypass_csp=True)
        try:
            cold = session(context, Path(tmp), args.queries, args.horizon, prefetch=0, think=0.0)
            warm = session(context, Path(tmp), args.queries, args.horizon, prefetch=1, think=args.think)
        finally:
            context.close()
    arrival = [t["ready_ms"] - t["arrived_ms"] for t in cold[1:]]
    waits = [t["after_answer_ms"] for t in warm[1:]]
    result = {
        "benchmark": "labeler_render",
        "size": "240x240",
        "horizon": args.horizon,
        "queries": args.queries,
        "arrival_to_ready_ms_median": round(statistics.median(arrival), 1),
        "arrival_to_ready_ms_min": round(min(arrival), 1),
        "arrival_to_ready_ms_max": round(max(arrival), 1),
        "first_query_arrival_to_ready_ms": round(cold[0]["ready_ms"] - cold[0]["arrived_ms"], 1),
        "person_wait_ms_median": round(statistics.median(waits), 1),
        "person_wait_ms_max": round(max(waits), 1),
        "think_s": args.think,
        "machine": machine(),
    }
    print(f"240x240, H={args.horizon}: query arrival -> both clips ready in the page: median "
          f"{result['arrival_to_ready_ms_median']} ms (min {result['arrival_to_ready_ms_min']}, "
          f"max {result['arrival_to_ready_ms_max']}; first query {result['first_query_arrival_to_ready_ms']} ms)")
    print(f"with prefetch 1 and {args.think:g} s per answer, the person waits: median "
          f"{result['person_wait_ms_median']} ms (max {result['person_wait_ms_max']} ms) for the next pair")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
