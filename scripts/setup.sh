#!/usr/bin/env bash
# Set up a fresh machine: a virtual environment in .venv with the package and its test tools.
# Safe to re-run; it only installs what is missing.
set -euo pipefail
cd "$(dirname "$0")/.."

PYTHON=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
    "$PYTHON" -m venv .venv
fi
# torch first and pinned exactly: the CPU wheel of 2.13.0 (a looser pin would pull a CUDA build).
.venv/bin/python -m pip install --quiet --disable-pip-version-check "torch==2.13.0"
.venv/bin/python -m pip install --quiet --disable-pip-version-check -e ".[test]"
echo "setup: $(.venv/bin/python -c 'import bridgepolicy, torch; print("bridgepolicy", bridgepolicy.__version__, "torch", torch.__version__)')"
