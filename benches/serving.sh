#!/usr/bin/env bash
# Service throughput and latency against concurrency, with batching on and off, over gRPC on loopback,
# plus the raw batched model throughput measured in the same run.
#
#   cargo build --release --bin drama && benches/serving.sh [DURATION_S] [VARIANT]
#
# Prints one JSON line per run (loadgen's report plus the server settings) and the model bench.
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=./target/release/drama
DURATION=${1:-20}
VARIANT=${2:-drama}
REQ=$(mktemp --suffix .json)
trap 'rm -f "$REQ"' EXIT
"$BIN" synth --out "$REQ" --planner "$VARIANT" 2>/dev/null

run() { # batch_size delay_ms concurrency
  local bs=$1 delay=$2 conc=$3
  "$BIN" serve --model-variant "$VARIANT" --http-addr 127.0.0.1:18480 --grpc-addr 127.0.0.1:18451 \
    --max-batch-size "$bs" --max-batch-delay-ms "$delay" --default-timeout-ms 600000 --max-queue-size 256 \
    --drain-grace-ms 0 >/dev/null 2>&1 &
  local pid=$!
  for _ in $(seq 1 300); do "$BIN" healthcheck --url http://127.0.0.1:18480/readyz 2>/dev/null && break; sleep 0.5; done
  "$BIN" loadgen --target 127.0.0.1:18451 --request "$REQ" --concurrency "$conc" --duration-s "$DURATION" \
    --timeout-ms 600000 \
    | python3 -c "import json,sys; r=json.load(sys.stdin); r.update(max_batch_size=$bs, max_batch_delay_ms=$delay); print(json.dumps(r))"
  kill -TERM "$pid"; wait "$pid" || true
}

for conc in 1 4 16 64; do
  run 8 2 "$conc"   # batching on
  run 1 0 "$conc"   # batching off
done
"$BIN" bench model --variants "$VARIANT" --batch-sizes 1,8 --iterations 3
