#!/usr/bin/env bash
# Short loopback load test of gRPC detarnet.v1.Registration/Register at N correspondences
# (default 2560) with h2load: a length-prefixed RegisterRequest built from the golden pair,
# concurrency 1 then 32. Extra arguments go to `detarnet serve`.
#
#   load/grpc.sh --max-in-flight 32
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
n=${N:-2560}
port=${PORT:-18091}
bin="$root/target/release/detarnet"
[ -x "$bin" ] || (cd "$root" && cargo build --release --locked)
body=$(mktemp)
trap 'rm -f "$body"' EXIT
python3 - "$root/tests/golden/detarnet-indoor.json" "$n" "$body" <<'PY'
import itertools, json, struct, sys
rows = json.load(open(sys.argv[1]))["correspondences"]
values = [v for row in itertools.islice(itertools.cycle(rows), int(sys.argv[2])) for v in row]
packed = struct.pack(f"<{len(values)}f", *values)
length, varint = len(packed), b""
while True:  # field 1 (correspondences), wire type 2, varint length
    byte, length = length & 0x7F, length >> 7
    varint += bytes([byte | (0x80 if length else 0)])
    if not length:
        break
message = b"\x0a" + varint + packed
open(sys.argv[3], "wb").write(b"\x00" + struct.pack(">I", len(message)) + message)
PY

"$bin" serve --http 127.0.0.1:0 --grpc "127.0.0.1:$port" --model-dir "$root/model" "$@" > /tmp/detarnet-grpc-load.log 2>&1 &
pid=$!
for _ in $(seq 100); do
  grep -q ' ready' /tmp/detarnet-grpc-load.log 2>/dev/null && break
  sleep 0.2
done
url="http://127.0.0.1:$port/detarnet.v1.Registration/Register"
for c in 1 32; do
  echo "--- concurrency $c"
  h2load -n $((c == 1 ? 40 : 96)) -c "$c" -H 'content-type: application/grpc' -H 'te: trailers' -d "$body" "$url" \
    | grep -E "finished in|requests:|time for request"
done
echo "RSS $(awk '/VmRSS/ {print $2 / 1024 " MiB"}' "/proc/$pid/status")"
kill -TERM "$pid"
wait "$pid" && echo "server exited 0 after SIGTERM"
