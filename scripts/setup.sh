#!/usr/bin/env bash
# One set-up for a fresh machine. Heavy things live in a cache outside the clone
# (DETARNET_CACHE, default ~/.cache/detarnet) and are reused when present.
#
#   scripts/setup.sh serve   system packages, the onnxruntime library, release build
#   scripts/setup.sh all     the above plus the pinned Python environment (training, tests)
#                            and cargo-deny (the dependency check of the test command)
set -euo pipefail
mode=${1:-all}
root=$(cd "$(dirname "$0")/.." && pwd)
cache=${DETARNET_CACHE:-$HOME/.cache/detarnet}
ort_version=$(cat "$root/ONNXRUNTIME_VERSION")
mkdir -p "$cache/lib"

need_apt=()
command -v protoc >/dev/null || need_apt+=(protobuf-compiler)
[ "$mode" = all ] && ! ldconfig -p | grep -q libusb-1.0 && need_apt+=(libusb-1.0-0)
if [ ${#need_apt[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ]; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need_apt[@]}"
  else
    echo "setup: please install ${need_apt[*]} (apt-get needs root)" >&2; exit 1
  fi
fi

# onnxruntime shared library, taken from the PyPI wheel (ort's download-binaries cannot run here).
lib="$cache/lib/libonnxruntime.so.$ort_version"
if [ ! -f "$lib" ]; then
  tmp=$(mktemp -d)
  python3 -m pip download -q --no-deps --only-binary=:all: -d "$tmp" "onnxruntime==$ort_version"
  python3 - "$tmp" "$lib" <<'PY'
import glob, sys, zipfile
wheel = glob.glob(f"{sys.argv[1]}/onnxruntime-*.whl")[0]
with zipfile.ZipFile(wheel) as z:
    name = next(n for n in z.namelist() if n.endswith("capi/libonnxruntime.so." + sys.argv[2].rsplit(".so.", 1)[1]))
    open(sys.argv[2], "wb").write(z.read(name))
PY
  rm -rf "$tmp"
fi
echo "setup: onnxruntime library at $lib"

if [ "$mode" = all ]; then
  venv="$cache/venv"
  stamp="$venv/.requirements.sha256"
  want=$(sha256sum "$root/training/requirements.txt" | cut -d' ' -f1)
  if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
    [ -x "$venv/bin/python" ] || python3 -m venv "$venv"
    "$venv/bin/python" -m pip install -q --upgrade pip
    "$venv/bin/python" -m pip install -q -r "$root/training/requirements.txt"
    echo "$want" > "$stamp"
  fi
  echo "setup: python environment at $venv"

  deny_version=0.22.2
  tools="$cache/cargo-tools"
  if [ "$("$tools/bin/cargo-deny" --version 2>/dev/null)" != "cargo-deny $deny_version" ]; then
    cargo install -q --locked --root "$tools" cargo-deny --version "$deny_version"
  fi
  echo "setup: cargo-deny at $tools/bin"
fi

cd "$root"
cargo build --release --locked 2>&1 | tail -n 3
echo "setup: built target/release/detarnet"
