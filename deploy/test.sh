#!/usr/bin/env bash
# Run the test suite. First use creates .venv and installs the project with its test extras.
#   deploy/test.sh                 every test
#   deploy/test.sh -k codec -x     any pytest options
set -euo pipefail
cd "$(dirname "$0")/.."
source deploy/setup_env.sh
exec "$VENV/bin/python" -m pytest "$@"
