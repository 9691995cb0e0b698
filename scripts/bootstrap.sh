#!/usr/bin/env bash
# Creates .venv with Python 3.12 and installs knows-drake with its dev extra, once; later calls
# only reinstall when pyproject.toml changed. Also installs graphviz (for diagram drawings) when
# it is missing and apt-get can be used.
set -euo pipefail
cd "$(dirname "$0")/.."

find_python312() {
  local candidates=("${PYTHON:-}" python3.12)
  if command -v pyenv >/dev/null 2>&1; then
    candidates+=("$(pyenv root)"/versions/3.12*/bin/python3.12)
  fi
  candidates+=("$HOME"/.pyenv/versions/3.12*/bin/python3.12 /usr/bin/python3.12 /usr/local/bin/python3.12 python3)
  for candidate in "${candidates[@]}"; do
    [ -n "$candidate" ] || continue
    if command -v "$candidate" >/dev/null 2>&1 &&
       "$candidate" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 12))' 2>/dev/null; then
      command -v "$candidate"
      return 0
    fi
  done
  return 1
}

if [ ! -x .venv/bin/python ]; then
  if ! PY=$(find_python312); then
    echo "error: knows-drake needs Python 3.12 (lerobot requires it) and none was found." >&2
    echo "       Install it (e.g. 'pyenv install 3.12' or your package manager's python3.12)," >&2
    echo "       or point PYTHON at a 3.12 interpreter: PYTHON=/path/to/python3.12 make test" >&2
    exit 1
  fi
  echo "Creating .venv with $PY"
  "$PY" -m venv .venv
fi

stamp=".venv/.knows-drake-installed-$(sha1sum pyproject.toml | cut -c1-12)"
if [ ! -f "$stamp" ]; then
  echo "Installing knows-drake and its dependencies into .venv (several GB on first use)..."
  .venv/bin/python -m pip install --quiet --upgrade pip
  .venv/bin/python -m pip install --quiet -e '.[dev]'
  # openpi's published client (for the policy server's interop test) pins numpy < 2, which
  # lerobot cannot share: installed without its dependencies (its websocket client works with
  # numpy 2). dm-tree is what its action-chunk broker imports.
  .venv/bin/python -m pip install --quiet dm-tree
  .venv/bin/python -m pip install --quiet --no-deps openpi-client==0.1.2
  rm -f .venv/.knows-drake-installed-*
  touch "$stamp"
fi

if ! command -v dot >/dev/null 2>&1; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "Installing graphviz (diagram drawings)..."
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq graphviz) >/dev/null ||
      echo "warning: could not install graphviz; diagram drawings will be skipped" >&2
  else
    echo "note: graphviz 'dot' not found; install it to draw diagrams (e.g. apt-get install graphviz)" >&2
  fi
fi
