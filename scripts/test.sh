#!/usr/bin/env bash
# Every test and check, from a fresh machine: set-up, Rust lint and tests, Python lint and tests,
# a smoke run of the benchmark suite.
# DETARNET_DOCKER_TEST=1 also runs the container test (docker/test.sh).
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"
bash scripts/setup.sh all
# Kernel paths (onnxruntime's, the consensus's) depend on these; the tests must pass on any.
echo "== cpu: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs)," \
  "$(grep -m1 '^flags' /proc/cpuinfo | grep -oE 'avx2|fma|avx512f|avx512_vnni|avx_vnni|amx_tile' | sort -u | xargs)"
cache=${DETARNET_CACHE:-$HOME/.cache/detarnet}
venv=$cache/venv

echo "== rust: fmt, clippy, dependencies, tests (the decoders' fuzz corpus replayed in tests/decoders.rs)"
cargo fmt --all --check
cargo clippy --release --locked --all-targets -- -D warnings
# Licences, duplicate versions and sources (deny.toml says why advisories are not among them).
"$cache/cargo-tools/bin/cargo-deny" check licenses bans sources
cargo test --release --locked

echo "== python: ruff, pytest"
"$venv/bin/ruff" check .
"$venv/bin/ruff" format --check .
"$venv/bin/python" -m pytest -q training/tests clients/python/tests

echo "== api: schemathesis, every check, from the /openapi.json the server serves"
"$venv/bin/python" scripts/fuzz_api.py

echo "== bench: every script once, for seconds (bench/all.sh smoke; its numbers mean nothing)"
smoke=$(mktemp -d)
SMOKE=1 BENCH_OUT=$smoke bash bench/all.sh > "$smoke/all.log" 2>&1 || { tail -n 40 "$smoke/all.log"; exit 1; }
echo "bench smoke: ok ($smoke)"

if [ "${DETARNET_DOCKER_TEST:-0}" = 1 ]; then
  echo "== container"
  bash docker/test.sh
fi
