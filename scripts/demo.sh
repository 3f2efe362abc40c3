#!/usr/bin/env bash
# The main job (README): set up .venv/ where missing, then run `direg demo` on the built-in simulator.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup_venv.sh
source scripts/env.sh
exec direg demo "$@"
