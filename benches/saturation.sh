#!/usr/bin/env bash
# Served plans/s at saturation against the raw batched network, measured in alternation on the same cores:
# one server (batching on: up to 8 per batch, 2 ms delay) stays up; each round drives it with 64 gRPC clients
# for DURATION_S seconds, then times the network alone at batch 8 (`drama bench model`, plan-only) while the
# server is idle. On a machine whose speed drifts from minute to minute, a ratio from one pair of neighbouring
# measurements says more than two figures taken minutes apart. Loopback only.
#
#   cargo build --release --bin drama && benches/saturation.sh [ROUNDS] [DURATION_S] [PRECISION] [VARIANT]
#
# VARIANT is a full-size variant (default drama) or drama-mini, the shipped model (the default of
# `drama serve`), whose network is benchmarked from its config file.
#
# Prints one JSON line per round and a summary line: the median of the rounds' ratios and the ratio of the
# summed throughputs. SERVE_ARGS adds options to `drama serve` (for example "--cpu-threads 1").
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=./target/release/drama
ROUNDS=${1:-3}
DURATION=${2:-15}
PRECISION=${3:-bf16}
VARIANT=${4:-drama}
REQ=$(mktemp --suffix .json) LOG=$(mktemp --suffix .json)
pid=
cleanup() {
  if [ -n "$pid" ]; then kill -TERM "$pid" 2>/dev/null || true; wait "$pid" 2>/dev/null || true; fi
  rm -f "$REQ" "$LOG"
}
trap cleanup EXIT
if [ "$VARIANT" = drama-mini ]; then NET=(--model-config models/drama-mini.json); else NET=(--variants "$VARIANT"); fi
"$BIN" synth --texture --out "$REQ" --planner "$VARIANT"

"$BIN" serve --model-variant "$VARIANT" --precision "$PRECISION" --http-addr 127.0.0.1:18480 \
  --grpc-addr 127.0.0.1:18451 --max-batch-size 8 --max-batch-delay-ms 2 --default-timeout-ms 600000 \
  --max-queue-size 256 --drain-grace-ms 0 ${SERVE_ARGS:-} >/dev/null 2>&1 &
pid=$!
for _ in $(seq 1 300); do "$BIN" healthcheck --url http://127.0.0.1:18480/readyz 2>/dev/null && break; sleep 0.5; done
kill -0 "$pid" 2>/dev/null && "$BIN" healthcheck --url http://127.0.0.1:18480/readyz \
  || { echo "the server did not become ready" >&2; exit 1; }

for round in $(seq 1 "$ROUNDS"); do
  served=$("$BIN" loadgen --target 127.0.0.1:18451 --request "$REQ" --concurrency 64 --duration-s "$DURATION" \
    --timeout-ms 600000 | python3 -c "import json,sys; print(json.load(sys.stdin)['throughput_rps'])")
  net_ms=$("$BIN" bench model "${NET[@]}" --batch-sizes 8 --iterations 5 --conv-backends nhwc \
    --precisions "$PRECISION" 2>/dev/null \
    | python3 -c "import json,sys; print(json.load(sys.stdin)['results'][0]['trajectory_only_ms_per_sample'])")
  python3 -c "
import json
s, ms = $served, $net_ms
print(json.dumps({'round': $round, 'precision': '$PRECISION', 'serve_args': '${SERVE_ARGS:-}', 'served_plans_per_s': round(s, 2),
                  'network_plans_per_s': round(1e3 / ms, 2), 'ratio': round(s * ms / 1e3, 3)}))" | tee -a "$LOG"
done

python3 - "$LOG" <<'EOF'
import json, statistics, sys
rows = [json.loads(l) for l in open(sys.argv[1])]
served = sum(r["served_plans_per_s"] for r in rows)
net = sum(r["network_plans_per_s"] for r in rows)
print(json.dumps({"rounds": len(rows), "precision": rows[0]["precision"],
                  "median_ratio": round(statistics.median(r["ratio"] for r in rows), 3),
                  "pooled_ratio": round(served / net, 3)}))
EOF
