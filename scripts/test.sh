#!/usr/bin/env bash
# The test command (README, CI): set up .venv/ where missing, check lint, format and types first
# (a fast failure; settings in pyproject.toml), then run every test, slow ones too.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup_venv.sh
source scripts/env.sh
echo "ruff check, ruff format --check, mypy direg_core" >&2
ruff check --quiet .
ruff format --check --quiet .
mypy
exec python -m pytest "$@"
