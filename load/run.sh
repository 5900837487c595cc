#!/usr/bin/env bash
# Short loopback load test of POST /register at N correspondences (default 2560), taken from
# the golden pair. Starts the release binary with any extra flags given, runs wrk at
# concurrency 1 and 32, reports latency, status counts and the server's RSS, then stops the
# server with SIGTERM and checks it exits 0.
#
#   load/run.sh                                  # shipped defaults
#   load/run.sh --workers 1 --intra-op-threads 2 # any `detarnet serve` flags
#   N=10000 DURATION=10s load/run.sh
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
n=${N:-2560}
duration=${DURATION:-15s}
port=${PORT:-18080}
bin="$root/target/release/detarnet"
[ -x "$bin" ] || (cd "$root" && cargo build --release --locked)
body=$(mktemp)
trap 'rm -f "$body"' EXIT
python3 - "$root/tests/golden/detarnet-indoor.json" "$n" > "$body" <<'PY'
import itertools, json, sys
rows = json.load(open(sys.argv[1]))["correspondences"]
print(json.dumps({"correspondences": list(itertools.islice(itertools.cycle(rows), int(sys.argv[2])))}))
PY

"$bin" serve --http "127.0.0.1:$port" --grpc 127.0.0.1:0 --model-dir "$root/model" "$@" > /tmp/detarnet-load.log 2>&1 &
pid=$!
for _ in $(seq 100); do
  curl -sf "http://127.0.0.1:$port/ready" > /dev/null && break
  sleep 0.2
done
rss() { awk '/VmRSS/ {print $2 / 1024 " MiB"}' "/proc/$pid/status"; }
echo "server flags: $* (N=$n, $duration per run); RSS after warm-up $(rss)"
for c in 1 32; do
  echo "--- concurrency $c"
  wrk -t "$([ "$c" -ge 2 ] && echo 2 || echo 1)" -c "$c" -d "$duration" --timeout 30s \
    -s "$root/load/register.lua" "http://127.0.0.1:$port" -- "$body" \
    | grep -E "Requests/sec|status|latency p50|Socket errors"
  echo "RSS $(rss)"
done
curl -s "http://127.0.0.1:$port/metrics" | grep -E '^detarnet_batch_size_(sum|count)' || true
kill -TERM "$pid"
wait "$pid" && echo "server exited 0 after SIGTERM"
