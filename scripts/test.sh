#!/usr/bin/env bash
# Runs the test suite in the project's virtual environment. pytest exits 5 when it collects no
# tests: that is a broken suite, not a pass, so it is reported and fails.
set -uo pipefail
cd "$(dirname "$0")/.."
.venv/bin/python -m pytest -q "$@"
rc=$?
if [ "$rc" -eq 5 ]; then
  echo "error: pytest collected no tests" >&2
  exit 1
fi
exit "$rc"
