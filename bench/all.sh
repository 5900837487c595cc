#!/usr/bin/env bash
# Every benchmark of BENCHMARKS.md in order, then the plots: ~25 min on the quiet 2-core machine.
#
#   bench/all.sh            # the real run, into bench/results/
#   SMOKE=1 bench/all.sh    # seconds-long smoke of every script under nice, into /tmp/bench-smoke/
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"
py=$HOME/.cache/detarnet/venv/bin/python
export PYTHONPATH=$root
if [ "${SMOKE:-0}" = 1 ]; then
  out=/tmp/bench-smoke
  mkdir -p "$out"
  nice -n 15 bench/load.sh --duration 1 --concurrency 1 16 --sizes 512 --out "$out/load.json"
  nice -n 15 "$py" bench/limit.py --sizes 512 --repeats 3 --budget-s 0.5 --load "$out/load.json" --out "$out/limit.json"
  nice -n 15 "$py" bench/quant.py --pairs 2 --rounds 3 --budget-s 5 --out "$out/quant.json"
  nice -n 15 "$py" bench/peers.py --pairs 2 --ransac-pairs 1 --eager-pairs 1 --ransac-budget-s 1 --out "$out/peers.json"
  exit 0
fi
cargo build --release --locked  # a no-op when target/release/detarnet is up to date with src/
bench/load.sh
small=model/detarnet-indoor-small.onnx  # the model that meets the latency target, measured alike
bench/load.sh --out bench/results/load-small.json -- --default-model detarnet-indoor-small
# Two other server configurations at c = 1 and 8 (the c=8 scaling target), protobuf only.
bench/load.sh --concurrency 1 8 --sizes --protocols http-protobuf --out bench/results/load-workers2.json \
  -- --workers 2 --intra-op-threads 1
bench/load.sh --concurrency 1 8 --sizes --protocols http-protobuf --out bench/results/load-batch8.json \
  -- --max-batch 8 --batch-window-us 2000
bench/models_paired.sh  # every shipped model as the default, in turn
"$py" bench/limit.py
"$py" bench/limit.py --onnx "$small" --load bench/results/load-small.json --out bench/results/limit-small.json
"$py" bench/quant.py
"$py" bench/peers.py
"$py" bench/peers.py --onnx "$small" --ransac-pairs 1 --ransac-budget-s 1 --out bench/results/peers-small.json
"$py" bench/plots.py
