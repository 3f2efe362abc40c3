#!/usr/bin/env bash
# Create .venv/ at the repo root with every pinned dependency (idempotent; fast when present).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
# open3d needs the system libusb; install it where we can (root on Debian/Ubuntu), else say so.
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    (apt-get update -qq && apt-get install -y -qq libusb-1.0-0) >/dev/null
  else
    echo "open3d needs the system library libusb-1.0-0: sudo apt-get install libusb-1.0-0" >&2
    exit 1
  fi
fi
stamp=.venv/.direg-installed
if [ ! -f "$stamp" ] || ! cmp -s requirements.txt "$stamp"; then
  [ -x .venv/bin/python ] || "$PY" -m venv .venv
  .venv/bin/pip install -q --disable-pip-version-check torch==2.13.0 2> >(grep -v '^WARNING: Location' >&2)
  .venv/bin/pip install -q --disable-pip-version-check -r requirements.txt 2> >(grep -v '^WARNING: Location' >&2)
  .venv/bin/pip install -q --disable-pip-version-check --no-deps --no-build-isolation -e . 2> >(grep -v '^WARNING: Location' >&2)
  cp requirements.txt "$stamp"
fi
