#!/usr/bin/env bash
# Lint, format check, types and function length: what .ci/run runs before the tests.
# Usage: bash scripts/lint.sh
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
$PY -m ruff check .
$PY -m ruff format --check .
$PY -m mypy
$PY scripts/check_function_length.py --allow scripts/function_length_allow.txt
