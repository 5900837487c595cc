#!/usr/bin/env bash
# End-to-end test of the container, on a machine with no Docker daemon and no image registry:
# podman builds the runtime image from docker/Dockerfile itself, runs it as a user would, and
# checks what comes back.
#
#   bash docker/test.sh            (from the repository root, as root)
#
# 1. base image: docker/mkbase.sh makes a debian:bookworm-slim stand-in with debootstrap
#    (cached under $DETARNET_CACHE/docker, default ~/.cache/detarnet/docker) and passes it in as
#    the RUNTIME_IMAGE build argument.
# 2. image: `--target runtime-prebuilt`, fed the host's release binary, the onnxruntime library
#    and model/ through a staging folder as build context (no rust image needed).
# 3. container: podman run --runtime runc, read-only root fs, all capabilities dropped, 1 GiB
#    memory limit, ports published on ephemeral 127.0.0.1 ports; waits for /ready.
# 4. checks: image metadata (user, ports, healthcheck, stop signal, exec-form entrypoint), PID 1
#    is detarnet as uid 10001, HEALTHCHECK passes, a golden registration over HTTP (JSON) and
#    gRPC (python grpcio from the project's environment) matches model/golden to 1e-3, health and
#    reflection over gRPC, then SIGTERM in the middle of a burst: every in-flight request must
#    complete and the container must exit 0.
# 5. prints image size, start-to-ready time, memory, drain time; removes container and image
#    (KEEP_IMAGE=1 keeps the image).
#
# DETARNET_TEST_TARGET=runtime builds the whole Dockerfile instead (build stage included: apt,
# the onnxruntime wheel from PyPI and crates.io from inside the build, a full release build,
# ~10 min on 2 cores), on a local stand-in for the rust image that borrows the host's
# toolchain (docker/mkbase.sh rust), then runs the same checks on that image.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"
cache=${DETARNET_CACHE:-$HOME/.cache/detarnet}
ort_version=$(cat ONNXRUNTIME_VERSION)
model=${DETARNET_TEST_MODEL:-detarnet-indoor-small}
golden=model/golden/$model.json
image=${DETARNET_TEST_IMAGE:-localhost/detarnet:test}
name=detarnet-test-$$
keep_image=${KEEP_IMAGE:-0}
podman_opts=(--runtime runc)
limits=(--ulimit nofile=1000:1000 --ulimit nproc=1000:1000)
passed=0 failed=0
t_script=$(date +%s.%N)

say()  { echo "== $*"; }
ok()   { echo "ok   $*"; passed=$((passed + 1)); }
bad()  { echo "FAIL $*"; failed=$((failed + 1)); }
is()   { local what=$1; shift; if "$@"; then ok "$what"; else bad "$what"; fi; }
since() { python3 -c "import sys; print(f'{float(sys.argv[2]) - float(sys.argv[1]):.2f}')" "$1" "$(date +%s.%N)"; }
mib() { python3 -c "import sys; print(f'{int(sys.argv[1]) / 2**20:.1f} MiB')" "$1"; }

[ "$(id -u)" = 0 ] || { echo "docker/test.sh: run as root (rootful podman)" >&2; exit 1; }
tmp=$(mktemp -d)
cleanup() {
  podman rm -f -t 0 "$name" "$name-x" >/dev/null 2>&1 || true
  [ "$keep_image" = 1 ] || podman rmi -f "$image" >/dev/null 2>&1 || true
  rm -rf "$tmp"
}
trap cleanup EXIT

# ------------------------------------------------------------------------------- prerequisites
say "prerequisites"
need=()
for tool in podman runc debootstrap curl; do command -v "$tool" >/dev/null || need+=("$tool"); done
python3 -c 'import ensurepip' 2>/dev/null || need+=(python3-venv)
if [ ${#need[@]} -gt 0 ]; then
  echo "installing ${need[*]}"
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need[@]}" >/dev/null
fi
lib=${ORT_DYLIB_PATH:-$cache/lib/libonnxruntime.so.$ort_version}
[ -f "$lib" ] || bash scripts/setup.sh serve
target=${DETARNET_TEST_TARGET:-runtime-prebuilt}
case "$target" in runtime-prebuilt|runtime) ;; *) echo "DETARNET_TEST_TARGET: runtime-prebuilt or runtime" >&2; exit 1 ;; esac
[ "$target" = runtime ] || cargo build --release --locked --bin detarnet 2>&1 | tail -n 1
bin=target/release/detarnet
[ "$target" = runtime ] && bin=/dev/null
{ [ "$target" = runtime ] || [ -x "$bin" ]; } && [ -f "$lib" ] && [ -f "model/$model.onnx" ] && [ -f "$golden" ] || {
  echo "docker/test.sh: need $bin, $lib, model/$model.onnx and $golden" >&2; exit 1; }

# The gRPC client's packages (grpcio, tools, health, reflection) are in the project's lock.
py=$cache/venv/bin/python
[ -x "$py" ] || bash scripts/setup.sh all
mkdir -p "$tmp/stubs"
"$py" -m grpc_tools.protoc -Iproto --python_out="$tmp/stubs" --grpc_python_out="$tmp/stubs" proto/detarnet.proto

# ---------------------------------------------------------------------------------- the image
say "base image"
base=$(bash docker/mkbase.sh)

t0=$(date +%s.%N)
# --format docker: the OCI image format has no HEALTHCHECK.
if [ "$target" = runtime-prebuilt ]; then
  say "image build (target runtime-prebuilt, base $base)"
  ctx=$tmp/context
  mkdir -p "$ctx/bin" "$ctx/lib" "$ctx/model/golden"
  cp "$bin" "$ctx/bin/detarnet"
  cp "$lib" "$ctx/lib/libonnxruntime.so.$ort_version"
  cp model/*.onnx model/*.json "$ctx/model/"
  cp model/golden/detarnet-*.json "$ctx/model/golden/"
  # --network none: this build needs nothing from outside (the base has curl). RUST_IMAGE
  # points at the local base too, so that nothing ever asks a registry for the unused stage.
  podman build "${podman_opts[@]}" "${limits[@]}" --format docker --pull=never --network none \
    --build-arg "RUNTIME_IMAGE=$base" --build-arg "RUST_IMAGE=$base" --build-arg "ORT_VERSION=$ort_version" \
    -f docker/Dockerfile --target runtime-prebuilt -t "$image" "$ctx" > "$tmp/build.log" 2>&1 \
    || { tail -n 30 "$tmp/build.log"; exit 1; }
else
  # The whole Dockerfile, build stage included (apt, PyPI, crates.io from inside the build),
  # with a local stand-in for rust:1.95-bookworm that borrows the host's toolchain.
  rust_image=$(bash docker/mkbase.sh rust)
  say "image build (target runtime, build stage on $rust_image, base $base)"
  # --layers=false: keep no 470 MB build-stage image per run; the cargo registry and target
  # cache mounts persist anyway, so a rerun compiles incrementally.
  podman build "${podman_opts[@]}" "${limits[@]}" --format docker --pull=never --layers=false \
    -v "$(rustc --print sysroot):/usr/local/rustup/toolchains/host:ro" \
    --build-arg "RUNTIME_IMAGE=$base" --build-arg "RUST_IMAGE=$rust_image" --build-arg "ORT_VERSION=$ort_version" \
    -f docker/Dockerfile --target runtime -t "$image" . > "$tmp/build.log" 2>&1 \
    || { tail -n 30 "$tmp/build.log"; exit 1; }
  podman create --name "$name-x" "$image" > /dev/null
  podman cp "$name-x:/usr/local/bin/detarnet" "$tmp/detarnet"
  podman rm "$name-x" > /dev/null 2>&1
  bin=$tmp/detarnet
fi
build_s=$(since "$t0")
size=$(podman image inspect -f '{{.Size}}' "$image")
base_size=$(podman image inspect -f '{{.Size}}' "$base")
echo "built $image in ${build_s} s: $(mib "$size") (base $(mib "$base_size"); binary $(mib "$(stat -c %s "$bin")"), onnxruntime $(mib "$(stat -c %s "$lib")"), models $(mib "$(du -cb model/*.onnx model/*.json | tail -n1 | cut -f1)"))"

cfg=$(podman image inspect -f '{{.Config.User}}|{{json .Config.ExposedPorts}}|{{.Config.StopSignal}}|{{json .Config.Entrypoint}}|{{json .Config.Healthcheck.Test}}' "$image")
echo "config: $cfg"
IFS='|' read -r c_user c_ports c_stop c_entry c_health <<< "$cfg"
is "image: runs as non-root user 10001" [ "${c_user%%:*}" = 10001 ]
is "image: exposes 8080/tcp and 50051/tcp" grep -q '"8080/tcp".*"50051/tcp"\|"50051/tcp".*"8080/tcp"' <<< "$c_ports"
is "image: STOPSIGNAL SIGTERM" [ "$c_stop" = SIGTERM ]
is "image: exec-form ENTRYPOINT (no shell)" [ "$c_entry" = '["/usr/local/bin/detarnet"]' ]
is "image: HEALTHCHECK probes /ready" grep -q '/ready' <<< "$c_health"
is "image: smaller than 250 MiB" [ "$size" -lt $((250 * 1024 * 1024)) ]
slim() {
  podman run --rm "${podman_opts[@]}" "${limits[@]}" --entrypoint sh "$image" -c \
    '! command -v cargo && ! command -v rustc && ! command -v gcc && command -v curl' > /dev/null 2>&1
}
is "image: no build toolchain inside (cargo, rustc, gcc); curl there for the HEALTHCHECK" slim

# ------------------------------------------------------------------------------ the container
say "run"
t_run=$(date +%s.%N)
podman run -d --name "$name" "${podman_opts[@]}" "${limits[@]}" \
  --read-only --cap-drop ALL --security-opt no-new-privileges --memory 1g \
  -e DETARNET_DEFAULT_MODEL="$model" -e DETARNET_MAX_IN_FLIGHT=8 -p 127.0.0.1::8080 -p 127.0.0.1::50051 "$image" > /dev/null 2> "$tmp/run.err" \
  || { cat "$tmp/run.err"; exit 1; }
# (Eight in flight: the drain test's eight clients are all admitted, none shed.)
# (podman schedules HEALTHCHECKs with systemd timers; without systemd it says so on stderr and
# runs them on demand only: `podman healthcheck run` below.)
grep -v 'systemd' "$tmp/run.err" || true
http_port=$(podman port "$name" 8080/tcp | head -n1 | sed 's/.*://')
grpc_port=$(podman port "$name" 50051/tcp | head -n1 | sed 's/.*://')
echo "published: http 127.0.0.1:$http_port, grpc 127.0.0.1:$grpc_port"
ready=""
for _ in $(seq 1 600); do
  if curl -fsS -o /dev/null --max-time 1 "http://127.0.0.1:$http_port/ready" 2>/dev/null; then
    ready=$(since "$t_run"); break
  fi
  [ "$(podman inspect -f '{{.State.Running}}' "$name")" = true ] || break
  sleep 0.05
done
if [ -z "$ready" ]; then
  bad "container became ready"; podman logs "$name" 2>&1 | tail -n 30
  echo "docker/test.sh: $passed passed, $failed failed"; exit 1
fi
ok "container ready: podman run -> /ready 200 in ${ready} s"
top=$(podman top "$name" pid user args 2>/dev/null | awk 'NR > 1 && $1 == 1')
echo "PID 1: $top"
is "PID 1 is detarnet itself (exec form), not a shell" grep -q '^ *1 .*/usr/local/bin/detarnet serve' <<< "$top"
is "server runs as uid 10001" [ "$(podman exec "$name" id -u)" = 10001 ]
is "HEALTHCHECK command passes (podman healthcheck run)" podman healthcheck run "$name"

# ---------------------------------------------------------------------------------- the checks
count() { # adds a client run's ok/FAIL lines to the totals
  local log=$1
  passed=$((passed + $(grep -c '^ok ' "$log" || true)))
  failed=$((failed + $(grep -c '^FAIL ' "$log" || true)))
}
say "HTTP"
timeout 120 "$py" docker/client.py http --http "$http_port" --golden "$golden" | tee "$tmp/http.log" || true
count "$tmp/http.log"
say "gRPC"
timeout 120 "$py" docker/client.py grpc --grpc "$grpc_port" --golden "$golden" --stubs "$tmp/stubs" | tee "$tmp/grpc.log" || true
count "$tmp/grpc.log"
mem=$(podman stats --no-stream --format '{{.MemUsage}}' "$name" 2>/dev/null || echo "n/a")
echo "memory after the checks: $mem"

say "SIGTERM during a burst"
pid=$(podman inspect -f '{{.State.Pid}}' "$name")
timeout 180 "$py" docker/client.py drain --http "$http_port" --grpc "$grpc_port" --golden "$golden" \
  --stubs "$tmp/stubs" --pid "$pid" --before "${DRAIN_BURST_S:-3}" | tee "$tmp/drain.log" || true
count "$tmp/drain.log"
code=$(timeout 60 podman wait "$name" 2>/dev/null || echo timeout)
drain_s=$(sed -n 's/.*PID 1 gone \([0-9.]*\) s.*/\1/p' "$tmp/drain.log")
is "container exited 0 after SIGTERM (exit code: $code)" [ "$code" = 0 ]
echo "server log, start-up and shutdown lines (JSON logs, the image's default):"
podman logs "$name" 2>&1 | python3 -c '
import json, sys
keep = ("models loaded", "listening", "ready", "shutdown signal received, draining", "shut down")
for line in sys.stdin:
    try:
        r = json.loads(line)
    except ValueError:
        print("     " + line.rstrip()[:200]); continue
    f = dict(r.get("fields", {}))
    msg = f.pop("message", "")
    if msg in keep or r.get("level") in ("WARN", "ERROR"):
        ts, level = r.get("timestamp", "")[11:23], r.get("level")
        print(f"     {ts} {level} {msg} " + " ".join(f"{k}={v}" for k, v in f.items())[:160])
'

# ------------------------------------------------------------------------------------ summary
say "summary"
echo "image size:      $(mib "$size") ($image, base $(mib "$base_size"))"
echo "image build:     ${build_s} s"
echo "start to ready:  ${ready} s (podman run -> first /ready 200)"
echo "memory:          $mem (after the HTTP and gRPC checks)"
echo "drain:           $(grep -o 'requests in flight.*' "$tmp/drain.log" | head -n1); PID 1 exited ${drain_s:-?} s after SIGTERM"
echo "whole test:      $(since "$t_script") s"
echo "docker/test.sh: $passed passed, $failed failed"
[ "$failed" = 0 ]
