"""A labeler that pulls one query under a lease, prints its id and then hangs until killed.

    python tests/procs/reward_labeler.py --run RUN --connect EP --id lab-dies --lease-s 2
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from pbrl.bus import schema as S
from pbrl.bus.session import Bus
from pbrl.config import add_bus_arguments, bus_config_from_args


def main() -> int:
    parser = argparse.ArgumentParser()
    add_bus_arguments(parser)
    parser.add_argument("--run", required=True)
    parser.add_argument("--id", required=True)
    parser.add_argument("--lease-s", type=float, required=True)
    args = parser.parse_args()
    with Bus(bus_config_from_args(args), args.run, role="labeler", process_id=args.id) as bus:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            got = bus.query(bus.topics.queries_next(args.id), S.PreferenceQuery,
                            parameters=f"lease_s={args.lease_s}", timeout=2)
            if got:
                print(json.dumps({"query_id": got[0].msg.query_id,
                                  "lease_expires_ns": got[0].msg.lease_expires_ns}), flush=True)
                while True:
                    time.sleep(1)
            time.sleep(0.05)
    print("no query within 30 s", file=sys.stderr)
    return 1


if __name__ == "__main__":
    sys.exit(main())
