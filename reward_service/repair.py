"""``pbrl state repair DIR``: rewrite a damaged journal with every intact record, keeping the
original beside it (reward_service.store.repair_journal)."""

from __future__ import annotations

import argparse
import sys

from reward_service.store import StateError, repair_journal


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="pbrl state repair", description=__doc__)
    p.add_argument("dir", help="the state directory (--state-dir of the reward service)")
    args = p.parse_args(argv)
    try:
        report = repair_journal(args.dir)
    except StateError as exc:
        print(f"pbrl state repair: error: {exc}", file=sys.stderr)
        return 2
    print("\n".join(report.lines()))
    return 0
