#!/usr/bin/env bash
# Service throughput and latency against concurrency, with batching on and off, over gRPC on loopback,
# plus the raw batched model throughput measured in the same run.
#
#   cargo build --release --bin drama && benches/serving.sh [DURATION_S] [VARIANT] [PRECISION] [CONCURRENCIES]
#
# PRECISION is the server's --precision (fp32 or bf16, default fp32); CONCURRENCIES a space-separated list
# (default "1 4 16 64"). Prints one JSON line per run (loadgen's report plus the server settings), then the
# example request (examples/plan_request.json) end to end over REST with one client, then the model and features
# benches and the plans/s ceiling they give together.
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=./target/release/drama
DURATION=${1:-20}
VARIANT=${2:-drama}
PRECISION=${3:-fp32}
CONCURRENCIES=${4:-1 4 16 64}
REQ=$(mktemp --suffix .json) MODEL=$(mktemp --suffix .json) FEAT=$(mktemp --suffix .json)
pid=
# A failing step must not leave a server on the ports.
cleanup() {
  if [ -n "$pid" ]; then kill -TERM "$pid" 2>/dev/null || true; wait "$pid" 2>/dev/null || true; fi
  rm -f "$REQ" "$MODEL" "$FEAT"
}
trap cleanup EXIT
"$BIN" synth --texture --out "$REQ" --planner "$VARIANT"

start() { # batch_size delay_ms
  "$BIN" serve --model-variant "$VARIANT" --precision "$PRECISION" --http-addr 127.0.0.1:18480 --grpc-addr 127.0.0.1:18451 \
    --max-batch-size "$1" --max-batch-delay-ms "$2" --default-timeout-ms 600000 --max-queue-size 256 \
    --drain-grace-ms 0 >/dev/null 2>&1 &
  pid=$!
  for _ in $(seq 1 300); do "$BIN" healthcheck --url http://127.0.0.1:18480/readyz 2>/dev/null && break; sleep 0.5; done
}

run() { # batch_size delay_ms concurrency
  local bs=$1 delay=$2 conc=$3
  start "$bs" "$delay"
  "$BIN" loadgen --target 127.0.0.1:18451 --request "$REQ" --concurrency "$conc" --duration-s "$DURATION" \
    --timeout-ms 600000 \
    | python3 -c "import json,sys; r=json.load(sys.stdin); r.update(max_batch_size=$bs, max_batch_delay_ms=$delay, precision='$PRECISION'); print(json.dumps(r))"
  kill -TERM "$pid"; wait "$pid" || true; pid=
}

for conc in $CONCURRENCIES; do
  run 8 2 "$conc"   # batching on
  run 1 0 "$conc"   # batching off
done

# The example request end to end over REST, one client: decode, features, inference, response.
start 8 2
"$BIN" loadgen --protocol http --target 127.0.0.1:18480 --request examples/plan_request.json --concurrency 1 \
  --duration-s "$DURATION" --timeout-ms 600000 \
  | python3 -c "import json,sys; r=json.load(sys.stdin); r.update(example='examples/plan_request.json', protocol='http', precision='$PRECISION'); print(json.dumps(r))"
kill -TERM "$pid"; wait "$pid" || true; pid=

"$BIN" bench model --variants "$VARIANT" --batch-sizes 1,8 --iterations 3 --conv-backends nhwc --precisions "$PRECISION" \
  | tee "$MODEL"
"$BIN" bench features --iterations 10 --request "$REQ" | tee "$FEAT"

# What the cores can serve at most: each plan costs the network's batched time on all cores plus the features
# stage (decode, stitch, raster) of the load generator's request on one core, and both share the same cores. Served plans/s at saturation are
# to be read against both this ceiling and the network alone.
python3 - "$MODEL" "$FEAT" <<'EOF'
import json, os, sys
model, feat = (json.load(open(p)) for p in sys.argv[1:3])
b8 = [r for r in model["results"] if r["batch"] == 8][0]
net_s = b8["trajectory_only_ms_per_sample"] / 1e3
feat_s = feat["single_thread_ms"]["build"]["median"] / 1e3
cores = os.cpu_count()
print(json.dumps({
    "cores": cores,
    "network_plans_per_s": round(1 / net_s, 2),
    "features_core_ms": round(feat_s * 1e3, 1),
    "jpeg_simd": feat["jpeg_simd"],
    "ceiling_plans_per_s": round(cores / (cores * net_s + feat_s), 2),
}))
EOF
