#!/usr/bin/env bash
# Overload soak on loopback: a server with the default deadline and queue, serving the full-size DRAMA network
# (MODEL_VARIANT=drama-mini for the shipped default model), with the example request, is measured
# at capacity (closed loop, 2 clients), then offered FACTOR times that, open loop, for DURATION_S seconds,
# over gRPC and REST at once, with one in INVALID_EVERY requests malformed (an ego velocity of 1e39, finite in
# f64 but not in f32). Prints one JSON object: capacity, goodput and its ratio to capacity, answers by code
# with how fast each came, accepted-but-lost requests (connection errors and client timeouts: must be 0), the
# admitted requests' p99 and the server's peak RSS.
#
#   cargo build --release --bin drama && benches/overload.sh [DURATION_S] [FACTOR] [INVALID_EVERY] [PRECISION]
#
# Defaults: 60 s, 4x, every 10th request invalid, fp32. Not part of CI (it needs minutes of both cores).
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=./target/release/drama
DURATION=${1:-60}
FACTOR=${2:-4}
INVALID_EVERY=${3:-10}
PRECISION=${4:-fp32}
WORK=$(mktemp -d)
trap 'kill -TERM "${pid:-0}" 2>/dev/null || true; rm -rf "$WORK"' EXIT
BAD="$WORK/invalid.json"
python3 - "$BAD" <<'EOF'
import json, sys
req = json.load(open("examples/plan_request.json"))
req["scene"]["ego"]["velocity"]["x"] = 1e39
json.dump(req, open(sys.argv[1], "w"))
EOF

"$BIN" serve --model-variant "${MODEL_VARIANT:-drama}" --precision "$PRECISION" --http-addr 127.0.0.1:18580 --grpc-addr 127.0.0.1:18551 --drain-grace-ms 0 \
  >"$WORK/server.log" 2>&1 &
pid=$!
for _ in $(seq 1 600); do "$BIN" healthcheck --url http://127.0.0.1:18580/readyz 2>/dev/null && break; sleep 0.5; done

# capacity: closed loop, two clients, the default 10 s deadline
"$BIN" loadgen --target 127.0.0.1:18551 --request examples/plan_request.json --concurrency 2 --duration-s 20 \
  --timeout-ms 10000 >"$WORK/capacity.json"
CAP=$(python3 -c "import json; print(json.load(open('$WORK/capacity.json'))['throughput_rps'])")
RATE=$(python3 -c "print($CAP * $FACTOR)")
# the offered load: valid requests over gRPC and REST (half each), invalid ones over both
share() { python3 -c "print($RATE * $1)"; }
VALID=$(python3 -c "print(1 - 1 / $INVALID_EVERY)")
"$BIN" loadgen --target 127.0.0.1:18551 --request examples/plan_request.json --rate "$(share "$VALID / 2")" \
  --concurrency 256 --duration-s "$DURATION" --timeout-ms 10000 >"$WORK/grpc.json" &
g=$!
"$BIN" loadgen --protocol http --target 127.0.0.1:18580 --request examples/plan_request.json \
  --rate "$(share "$VALID / 2")" --concurrency 256 --duration-s "$DURATION" --timeout-ms 10000 >"$WORK/http.json" &
h=$!
"$BIN" loadgen --target 127.0.0.1:18551 --request "$BAD" --rate "$(share "1 / $INVALID_EVERY / 2")" \
  --concurrency 64 --duration-s "$DURATION" --timeout-ms 10000 >"$WORK/bad_grpc.json" &
b1=$!
"$BIN" loadgen --protocol http --target 127.0.0.1:18580 --request "$BAD" --rate "$(share "1 / $INVALID_EVERY / 2")" \
  --concurrency 64 --duration-s "$DURATION" --timeout-ms 10000 >"$WORK/bad_http.json" &
b2=$!
wait $g $h $b1 $b2
RSS_KB=$(awk '/VmHWM/ {print $2}' "/proc/$pid/status")
python3 - "$WORK" "$CAP" "$FACTOR" "$RSS_KB" "$DURATION" "$PRECISION" <<'EOF'
import json, sys, os
work, cap, factor, rss_kb, duration, precision = sys.argv[1], float(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4]), float(sys.argv[5]), sys.argv[6]
runs = {n: json.load(open(os.path.join(work, n + ".json"))) for n in ["grpc", "http", "bad_grpc", "bad_http"]}
codes, lost = {}, 0
for name, r in runs.items():
    codes.setdefault("OK", 0)
    codes["OK"] += r["ok"]
    for c, n in r["errors"].items():
        codes[c] = codes.get(c, 0) + n
        if c in ("CONNECTION", "CLIENT_TIMEOUT"):
            lost += n
valid_ok = runs["grpc"]["ok"] + runs["http"]["ok"]
elapsed = max(runs["grpc"]["elapsed_s"], runs["http"]["elapsed_s"])
goodput = valid_ok / elapsed
p99 = max(runs["grpc"]["latency_ms"]["p99"], runs["http"]["latency_ms"]["p99"])
refusal_ms = {f"{n}:{c}": v["p99"] for n, r in runs.items() for c, v in r["error_latency_ms"].items()}
print(json.dumps({
    "precision": precision, "duration_s": duration, "offered_factor": factor,
    "capacity_plans_per_s": cap, "offered_per_s": cap * factor,
    "goodput_plans_per_s": goodput, "goodput_over_capacity": goodput / cap,
    "answers_by_code": codes, "accepted_but_lost": lost,
    "admitted_p99_ms": p99, "error_p99_ms": refusal_ms,
    "peak_rss_mib": rss_kb / 1024,
}, indent=1))
EOF
kill -TERM "$pid"; wait "$pid" || true
