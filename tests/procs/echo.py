"""A second OS process for transport tests.

Decodes every message of run RUN by its topic's schema and publishes it again under run
RUN-echo (same relative key), and serves the queryables reward/predict (mean = row sums of obs),
policy/latest and queries/next/* (the last such message it received).
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

import numpy as np

from pbrl.bus import schema as S
from pbrl.bus.session import Bus, BusClosed
from pbrl.config import add_bus_arguments, bus_config_from_args
from pbrl.bus.topics import schema_for


def main() -> int:
    parser = argparse.ArgumentParser()
    add_bus_arguments(parser)
    parser.add_argument("--run", required=True)
    args = parser.parse_args()
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with Bus(bus_config_from_args(args), args.run, role="echo", process_id="echo-0") as bus:
        inbox = bus.inbox(bus.topics.everything)
        serving = {key: bus.serve(bus.topics.key(key))
                   for key in ("reward/predict", "policy/latest", "queries/next/*")}
        last: dict[str, S.Message] = {}
        publishers = {}
        print("ready", flush=True)
        try:
            while not stop.is_set():
                sample = inbox.get(timeout=0.01)
                if sample is not None:
                    key = str(sample.key_expr)
                    relative = bus.topics.relative(key)
                    cls = schema_for(relative)
                    if cls is not None and not relative.startswith("status/echo"):
                        msg = S.decode(sample.payload.to_bytes(), cls, key)
                        last[type(msg).DESCRIPTOR.full_name] = msg
                        out = f"pbrl/{args.run}-echo/{relative}"
                        if out not in publishers:
                            publishers[out] = bus.publisher(out)
                        publishers[out].put(msg)
                for key, queryable in serving.items():
                    query = queryable.get(timeout=0)
                    if query is None:
                        continue
                    if key == "reward/predict":
                        request = S.decode(query.payload.to_bytes(), S.RewardPredictRequest, key)
                        obs = S.unpack(request.obs)
                        reply = S.RewardPredictReply(model_version=5)
                        S.pack(obs.sum(axis=1).astype(np.float32), reply.mean)
                        bus.reply(query, reply)
                    elif key == "policy/latest" and "pbrl.PolicyWeights" in last:
                        bus.reply(query, last["pbrl.PolicyWeights"])
                    elif key == "queries/next/*" and "pbrl.PreferenceQuery" in last:
                        bus.reply(query, last["pbrl.PreferenceQuery"])
                    query.drop()
        except BusClosed:
            pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
