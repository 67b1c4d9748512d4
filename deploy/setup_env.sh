# Sourced by run_all.sh and test.sh: make sure .venv exists and holds this checkout's install.
# Reinstalls only when pyproject.toml changed since the last install.
VENV="${DEEPIPC_VENV:-$PWD/.venv}"
PY="${PYTHON:-python3.11}"
if ! command -v "$PY" >/dev/null 2>&1; then
    PY=python3
fi
if ! "$PY" -c 'import sys; sys.exit(0 if sys.version_info[:2] == (3, 11) else 1)' 2>/dev/null; then
    echo "error: Python 3.11 is required (tried $PY); set PYTHON=/path/to/python3.11" >&2
    exit 2
fi
stamp="$VENV/.deepipc-installed"
if [ ! -x "$VENV/bin/python" ]; then
    echo "setting up $VENV (first use) ..." >&2
    "$PY" -m venv "$VENV"
fi
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
    echo "installing the project into $VENV ..." >&2
    "$VENV/bin/python" -m pip install --quiet -e '.[test]' >&2
    touch "$stamp"
fi
export PATH="$VENV/bin:$PATH"
