#!/usr/bin/env bash
# The test command (README, CI): set up .venv/ where missing, then run every test, slow ones too.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup_venv.sh
source scripts/env.sh
exec python -m pytest "$@"
