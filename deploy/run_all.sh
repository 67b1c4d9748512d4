#!/usr/bin/env bash
# Launch the whole pipeline (router, devices, nodes) from deploy/processes.toml.
# First use creates .venv and installs the project into it.
#   deploy/run_all.sh                      run until Ctrl-C
#   deploy/run_all.sh --duration 20        run headless for 20 s, then stop everything and print a summary
#   deploy/run_all.sh --device camera=real --set condition=evening
# Every option is `deepipc launch`'s: deploy/run_all.sh --help
set -euo pipefail
cd "$(dirname "$0")/.."
source deploy/setup_env.sh
exec "$VENV/bin/python" -m nodes launch "$@"
