#!/usr/bin/env bash
# The whole test suite: the fast slice, then the stress slice.
# Usage: bash scripts/test.sh [pytest args]
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
PY=.venv/bin/python
$PY -m pytest -q -m "not stress" "$@"
$PY -m pytest -q -m stress "$@"
