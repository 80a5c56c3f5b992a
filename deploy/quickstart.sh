#!/usr/bin/env bash
# One learning run on this host until `pbrl local` exists: router, recorder, SAC learner and one
# actor on Pendulum-v1 with the environment's reward, each its own process on loopback. Prints
# the evaluation returns, then the recorded log's summary. Usage: deploy/quickstart.sh [STEPS]
set -euo pipefail
cd "$(dirname "$0")/.."
PBRL=${PBRL:-.venv/bin/pbrl}
STEPS=${1:-8000}
RUN=quickstart-$(date +%Y%m%d-%H%M%S)
DIR=runs/$RUN
ENDPOINT=tcp/127.0.0.1:${PBRL_PORT:-7447}
mkdir -p "$DIR"
pids=()
cleanup() { for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; done; wait 2>/dev/null || true; }
trap cleanup EXIT

"$PBRL" router --listen "$ENDPOINT" > "$DIR/router.log" 2>&1 & pids+=($!)
sleep 1
"$PBRL" record --run "$RUN" --out "$DIR/log.mcap" --connect "$ENDPOINT" > "$DIR/recorder.log" 2>&1 & recorder=$!
pids+=($recorder)
sleep 2
"$PBRL" actor --run "$RUN" --env Pendulum-v1 --seed-steps 1000 --connect "$ENDPOINT" > "$DIR/actor.log" 2>&1 & pids+=($!)
echo "run $RUN: SAC on Pendulum-v1 for $STEPS env steps (logs in $DIR)"
"$PBRL" learner --run "$RUN" --algo sac --env Pendulum-v1 --total-env-steps "$STEPS" \
  --connect "$ENDPOINT" --set sac.learning_starts=1000 --set sac.hidden=[128,128] \
  --set sac.batch_size=128 --set eval_every_steps=2000 2>&1 | tee "$DIR/learner.log" | grep --line-buffered -E "eval return|done"
kill -INT "$recorder"; wait "$recorder" || true
"$PBRL" log info "$DIR/log.mcap" | head -20
