#!/usr/bin/env bash
# The two commands of the README. Both create (or reuse) ./.venv, so a fresh machine needs only Python 3.11+ and pip.
set -euo pipefail
cd "$(dirname "$0")"
venv() {
  if [ ! -x .venv/bin/python ]; then python3 -m venv .venv; fi
  local stamp=.venv/.installed-$1
  if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
    .venv/bin/python -m pip install -q --disable-pip-version-check --upgrade pip >/dev/null
    if [ "$1" = dev ]; then .venv/bin/python -m pip install -q --disable-pip-version-check -e '.[dev]'
    else .venv/bin/python -m pip install -q --disable-pip-version-check -e .; fi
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
    .venv/bin/python -m pytest -q
    ;;
  *)
    echo "usage: bash dev.sh demo [SESSION_DIR] | bash dev.sh test" >&2; exit 2 ;;
esac
