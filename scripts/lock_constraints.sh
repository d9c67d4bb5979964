#!/usr/bin/env bash
# Refresh constraints.txt from a new virtual environment: install the package's ranges (no constraints),
# run the README's test command, and write the resolved versions only if it passes.
#   bash scripts/lock_constraints.sh            (about 10 minutes on 2 cores)
set -euo pipefail
cd "$(dirname "$0")/.."
venv="$(mktemp -d)/venv"
python3 -m venv "$venv"
"$venv/bin/pip" install -q --disable-pip-version-check torch==2.13.0 -e ".[dev]"
"$venv/bin/python" -m pytest -q tests
{
  sed -n '1,3p' constraints.txt
  "$venv/bin/pip" freeze --exclude-editable | grep -v '^#' | sed 's/+cpu$//'
} > constraints.txt.tmp
mv constraints.txt.tmp constraints.txt
echo "constraints.txt updated from $venv"
