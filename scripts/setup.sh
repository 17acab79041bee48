#!/usr/bin/env bash
# Creates .venv with python3.12 and installs dvla-data with its pinned dependencies.
# Safe to re-run: an existing .venv is reused and only updated.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3.12}
if ! command -v "$PY" >/dev/null 2>&1 || ! "$PY" -c 'import sys; assert sys.version_info[:2] == (3, 12)' 2>/dev/null; then
  # pyenv machines: python3.12 exists but is not the global version.
  if command -v pyenv >/dev/null 2>&1 && v=$(pyenv versions --bare | grep -E '^3\.12(\.|$)' | tail -n1) && [ -n "$v" ]; then
    PY="$(pyenv root)/versions/$v/bin/python3.12"
  else
    echo "setup.sh: python3.12 is required (lerobot 0.6.1 needs Python 3.12)" >&2; exit 1
  fi
fi
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e '.[test,ray]'
