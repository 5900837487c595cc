#!/usr/bin/env bash
# Shipped models as the server's default in turn, round after round (a, b, a, b, ...), at
# c = 1 and 8 and N = 512 / 2560 / 10000, so that the machine's drift falls on all of them alike.
#
#   bench/models_paired.sh [ROUNDS [MODEL ...]]   # -> bench/results/<dir>/<model>-<round>.json
#
# MODEL defaults to every card in model/; OUT (default bench/results/models-paired) is the
# folder; LOAD_ARGS replaces bench/load.py's point arguments. bench/results/int8-paired/ came
# from the same loop over detarnet-indoor and -int8.
set -euo pipefail
cd "$(dirname "$0")/.."
py=${PYTHON:-${DETARNET_CACHE:-$HOME/.cache/detarnet}/venv/bin/python}
out=${OUT:-bench/results/models-paired}
mkdir -p "$out"
rounds=${1:-2}
shift || true
models=("$@")
if [ ${#models[@]} = 0 ]; then
  for card in model/*.json; do models+=("$(basename "$card" .json)"); done
fi
read -ra args <<< "${LOAD_ARGS:---concurrency 1 8 --sizes 512 2560 10000 --protocols http-json http-protobuf}"
for round in $(seq "$rounds"); do
  for model in "${models[@]}"; do
    "$py" bench/load.py "${args[@]}" --out "$out/$model-$round.json" -- --default-model "$model"
  done
done
