#!/usr/bin/env bash
# Install everything the test suite needs, then run the whole suite (the README's test command).
# Extra arguments go to pytest, e.g.  bash tests/run.sh -k protocol
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${PYTHON:-python3}"
"$PY" -m pip install --quiet --disable-pip-version-check -e ".[test]" ./clients/python_sdk
# The preview page's browser tests (tests/test_preview_*.py) drive Debian's chromium with Playwright's
# Python API.  Never "playwright install" (it downloads its own browser); the tests skip, with the reason,
# when either is missing (e.g. when not run as root).
if [ ! -x /usr/bin/chromium ]; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
        { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null; } \
            || echo "tests/run.sh: could not install chromium; the browser tests will be skipped" >&2
    else
        echo "tests/run.sh: /usr/bin/chromium missing (apt-get install chromium as root); browser tests will skip" >&2
    fi
fi
"$PY" -m pip install --quiet --disable-pip-version-check playwright \
    || echo "tests/run.sh: could not install playwright; the browser tests will be skipped" >&2
exec "$PY" -m pytest "$@"
