#!/usr/bin/env bash
# The Python package's tests: a venv in .venv-py (maturin, gymnasium, numpy, pytest from
# PyPI, python/requirements.txt), the extension built into it with `maturin develop`, then
# pytest on python/tests. `--release` builds the extension optimised (for the benchmarks).
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv-py}
if [ ! -x "$VENV/bin/python" ]; then
  python3 -m venv "$VENV"
fi
"$VENV/bin/pip" install -q -r python/requirements.txt
VENV_ABS=$(cd "$VENV" && pwd)
(cd python && VIRTUAL_ENV="$VENV_ABS" PATH="$VENV_ABS/bin:$PATH" "$VENV_ABS/bin/maturin" develop -q "$@")
"$VENV/bin/python" -m pytest -q python/tests
