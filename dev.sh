#!/usr/bin/env bash
# The two commands of the README. Both create (or reuse) ./.venv, so a fresh machine needs only Python 3.11+ and pip.
set -euo pipefail
cd "$(dirname "$0")"
venv() {
  if [ ! -x .venv/bin/python ]; then python3 -m venv .venv; fi
  local stamp=.venv/.installed-$1
  if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
    echo "dev.sh: installing into .venv (log: .venv/install.log)" >&2
    local spec=.; [ "$1" = dev ] && spec='.[dev]'
    if ! .venv/bin/python -m pip install --disable-pip-version-check -e "$spec" >.venv/install.log 2>&1; then
      tail -n 30 .venv/install.log >&2; echo "dev.sh: install failed (see .venv/install.log)" >&2; exit 1
    fi
    touch "$stamp"
  fi
}
case "${1:-}" in
  demo)
    venv run
    out=${2:-demo-session}
    .venv/bin/rig capture --positions hemisphere30.yaml --out "$out" --fit --overwrite
    ;;
  test)
    venv dev
    .venv/bin/ruff check rig cbm calib tests bench
    .venv/bin/mypy
    .venv/bin/python tests/import_contract.py
    .venv/bin/python -m pytest -q
    ;;
  *)
    echo "usage: bash dev.sh demo [SESSION_DIR] | bash dev.sh test" >&2; exit 2 ;;
esac
