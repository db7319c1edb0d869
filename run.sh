#!/usr/bin/env bash
# The project's two entry points; each creates the virtual environment first if it is missing.
#   bash run.sh train [PRESET] [FLAGS...]   default: the paper's method on FetchPickAndPlace-v4 for 5 epochs
#                                           (collects the default demo set first if missing), MLflow in ./mlflow.db
#   bash run.sh test  [PYTEST ARGS...]      the test suite
# Environment: VENV (default .venv), PYTHON (default python3.11, else python3 if it is >= 3.11).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")"
VENV=${VENV:-.venv}

pick_python() {
  for candidate in "${PYTHON:-}" python3.11 python3; do
    [ -n "$candidate" ] || continue
    if command -v "$candidate" >/dev/null 2>&1 &&
      "$candidate" -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null; then
      echo "$candidate"
      return
    fi
  done
  echo "run.sh: needs Python >= 3.11 (set PYTHON=/path/to/python3.11)" >&2
  exit 1
}

stamp="$VENV/.torchrl-demo-installed"
if [ ! -x "$VENV/bin/python" ] || [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ] || [ constraints.txt -nt "$stamp" ]; then
  py=$(pick_python)
  echo "run.sh: setting up $VENV with $py (pinned versions from constraints.txt)" >&2
  "$py" -m venv "$VENV"
  "$VENV/bin/python" -m pip install --quiet --upgrade pip
  "$VENV/bin/python" -m pip install --quiet -c constraints.txt -e ".[test,bench,minari,ray]"
  touch "$stamp"
fi

cmd=${1:-}
[ $# -gt 0 ] && shift
case "$cmd" in
  train)
    if [ $# -eq 0 ]; then set -- pick-and-place-ours --train.epochs 5; fi
    exec "$VENV/bin/python" -m recipes.train "$@"
    ;;
  test)
    exec "$VENV/bin/python" -m pytest "$@"
    ;;
  *)
    echo "usage: bash run.sh train [PRESET] [FLAGS...] | bash run.sh test [PYTEST ARGS...]" >&2
    exit 2
    ;;
esac
