# Sourced by scripts/*: create or reuse ./.venv and install the project from its own files.
# Re-installs only when pyproject.toml changed since the last install.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${CONVOY_VENV:-$ROOT/.venv}"
EXTRAS="${CONVOY_EXTRAS:-dev,viz,ui,ros2}"
PY="${PYTHON:-python3}"
if ! "$PY" -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null; then
  echo "convoy needs Python >= 3.11 (found: $("$PY" --version 2>&1)); set PYTHON=/path/to/python3.11" >&2
  exit 2
fi
if [ ! -x "$VENV/bin/python" ]; then
  "$PY" -m venv "$VENV"
fi
stamp="$VENV/.convoy-installed-$EXTRAS"
if [ ! -f "$stamp" ] || [ "$ROOT/pyproject.toml" -nt "$stamp" ]; then
  "$VENV/bin/python" -m pip install --quiet --upgrade pip >/dev/null 2>&1 || true
  # strict: the install is a link tree of exactly the packaged files (convoy.agents -> agents/ ...),
  # so tests/, benchmarks/ and scripts/ are not importable from the installed package
  if ! "$VENV/bin/python" -m pip install --quiet -e "$ROOT[$EXTRAS]" \
    --config-settings editable_mode=strict >"$VENV/.convoy-install.log" 2>&1; then
    cat "$VENV/.convoy-install.log" >&2
    exit 2
  fi
  touch "$stamp"
  rm -f "$VENV/.convoy-files"
fi
# A strict editable install links files, not folders: re-link when a file is added or removed.
files=$(cd "$ROOT" && find agents protocol sim -type f ! -path '*/__pycache__/*' | LC_ALL=C sort | cksum)
if [ "$(cat "$VENV/.convoy-files" 2>/dev/null)" != "$files" ]; then
  # setuptools' notes about strict mode go to a log: shown only when the re-link fails
  if ! "$VENV/bin/python" -m pip install --quiet --no-deps --no-build-isolation -e "$ROOT" \
    --config-settings editable_mode=strict >"$VENV/.convoy-install.log" 2>&1; then
    cat "$VENV/.convoy-install.log" >&2
    exit 2
  fi
  echo "$files" >"$VENV/.convoy-files"
fi
export PATH="$VENV/bin:$PATH"
cd "$ROOT"
