"""Recorder sustained throughput with zero loss, from publisher processes through a router.

    python bench/record.py [--publishers 2] [--count 3000] [--steps 200] [--json PATH]

Starts a router, the recorder and N publisher processes (pbrl.bus.loadgen, blocking congestion
control) on loopback. MB/s is the payload bytes of the recorded trajectory chunks divided by the
span of their log times (first to last message written). Zero loss: every chunk sent is in the
file, each source's sequence complete. Goal: >= 100 MB/s from 2 publishers.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:1] = [REPO]  # the repository root, not bench/ (see bench/_common.py)

from bench._common import free_port, machine, report  # noqa: E402
from pbrl.bus import topics as T  # noqa: E402
from pbrl.log.reader import LogReader  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--publishers", type=int, default=2)
    parser.add_argument("--count", type=int, default=3000, help="chunks per publisher")
    parser.add_argument("--steps", type=int, default=200, help="steps per chunk")
    parser.add_argument("--json", help="write the figures to this file")
    args = parser.parse_args()

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    run = f"bench{os.getpid()}"
    tmp = Path(tempfile.mkdtemp(prefix="pbrl-bench-"))
    out = tmp / "record.mcap"
    py = sys.executable
    started: list[subprocess.Popen] = []

    def start(*cmd):
        p = subprocess.Popen([py, *cmd], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                             start_new_session=True, text=True)
        started.append(p)
        return p

    try:
        start("-m", "pbrl.cli", "router", "--listen", endpoint)
        time.sleep(0.5)
        recorder = start("-m", "pbrl.cli", "record", "--run", run, "--out", str(out), "--connect", endpoint)
        pubs = [start("-m", "pbrl.bus.loadgen", "--run", run, "--id", f"pub-{i}", "--count", str(args.count),
                      "--steps", str(args.steps), "--connect", endpoint) for i in range(args.publishers)]
        sent = [json.loads(p.communicate(timeout=600)[0].strip().splitlines()[-1]) for p in pubs]
        expected = sum(s["sent"] for s in sent)
        # let the recorder write what is still in flight, then stop it cleanly
        time.sleep(1.0)
        os.killpg(recorder.pid, signal.SIGINT)
        recorder.communicate(timeout=120)
    finally:
        for p in started:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()

    seqs = collections.defaultdict(list)
    first = last = None
    nbytes = 0
    with LogReader(out) as log:
        for m in log.messages(topics=T.TRAJ_ALL):
            seqs[m.msg.header.source_id].append(m.msg.header.seq)
            nbytes += len(m.data)
            first = m.log_time_ns if first is None else first
            last = m.log_time_ns
    recorded = sum(len(v) for v in seqs.values())
    intact = all(sorted(v) == list(range(len(v))) for v in seqs.values())
    span = (last - first) / 1e9
    result = {
        "publishers": args.publishers,
        "chunk_steps": args.steps,
        "chunk_bytes": nbytes // max(recorded, 1),
        "sent": expected,
        "recorded": recorded,
        "lost": expected - recorded,
        "sequences_intact": intact,
        "recorded_MB": round(nbytes / 1e6, 1),
        "span_s": round(span, 3),
        "sustained_MBps": round(nbytes / span / 1e6, 1),
        "file_MB": round(out.stat().st_size / 1e6, 1),
        "goal_MBps": 100,
        "machine": machine(),
    }
    out.unlink()
    report(result, args.json)


if __name__ == "__main__":
    main()
