#!/usr/bin/env bash
# bench/load.py under a Python that has grpcio (the docker venv by default); all arguments pass on.
set -euo pipefail
exec "${PYTHON:-$HOME/.cache/detarnet/docker-venv/bin/python}" "$(dirname "$0")/load.py" "$@"
