#!/usr/bin/env bash
# Install everything the test suite needs, then run the whole suite (the README's test command).
# Extra arguments go to pytest, e.g.  bash tests/run.sh -k protocol
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${PYTHON:-python3}"
"$PY" -m pip install --quiet --disable-pip-version-check -e ".[test]" ./clients/python_sdk
exec "$PY" -m pytest "$@"
