#!/usr/bin/env bash
# The fp32 and int8 models as the server's default, alternately (fp32, int8, fp32, int8), at
# c = 1 and 8 and N = 512 / 2560 / 10000, so that the machine's drift falls on both alike.
#
#   bench/int8_paired.sh [ROUNDS]     # -> bench/results/int8-paired/{fp32,int8}-<round>.json
set -euo pipefail
cd "$(dirname "$0")/.."
out=bench/results/int8-paired
mkdir -p "$out"
args=(--concurrency 1 8 --sizes 512 2560 10000 --protocols http-json http-protobuf)
for round in $(seq "${1:-2}"); do
  bench/load.sh "${args[@]}" --out "$out/fp32-$round.json"
  bench/load.sh "${args[@]}" --out "$out/int8-$round.json" -- --default-model detarnet-indoor-int8
done
