"""A stand-in role for supervisor tests: prints numbered log lines, lives a while, then exits.

    python tests/procs/dying_role.py --lines 25 --live-s 1.0 --status 1
"""

from __future__ import annotations

import argparse
import sys
import time


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--lines", type=int, default=1, help="log lines to print first")
    parser.add_argument("--live-s", type=float, default=0.0, help="seconds to run before exiting")
    parser.add_argument("--status", type=int, default=1, help="exit status")
    parser.add_argument("--last-words", default="", help="a last log line before exiting")
    args = parser.parse_args()
    for i in range(args.lines):
        print(f"line {i:02d}", flush=True)
    time.sleep(args.live_s)
    if args.last_words:
        print(args.last_words, flush=True)
    return args.status


if __name__ == "__main__":
    sys.exit(main())
