#!/usr/bin/env bash
# Creates the virtualenv for `preco bench sim --evogym` (idempotent) and
# prints its Python's path on the last line.
#   bash bench/evogym_twin/setup.sh            # venv at /work/evogym-venv
#   EVOGYM_VENV=/some/dir bash bench/evogym_twin/setup.sh
# EvoGym 2.0.0's wheels on PyPI are built for CPython 3.7-3.10 only, so this
# needs a python3.10 (on PATH, or one pyenv has installed); it exits 2 when
# there is none, which CI reads as "skip the side-by-side run".
set -euo pipefail

VENV="${EVOGYM_VENV:-/work/evogym-venv}"
PY="$VENV/bin/python"

if [ ! -x "$PY" ]; then
    base=""
    for candidate in python3.10 "$(command -v pyenv >/dev/null 2>&1 && pyenv root)/versions/3.10"*/bin/python3.10 \
        "$HOME"/.pyenv/versions/3.10*/bin/python3.10; do
        # pyenv's shims answer `command -v` for versions they will not run.
        if [ -n "$candidate" ] && "$candidate" -c 'import venv' >/dev/null 2>&1; then
            base="$candidate"
            break
        fi
    done
    if [ -z "$base" ]; then
        echo "no python3.10 found (EvoGym's wheels need CPython <= 3.10)" >&2
        exit 2
    fi
    "$base" -m venv "$VENV"
fi

if ! "$PY" -c 'import evogym' 2>/dev/null; then
    "$PY" -m pip install --quiet --retries 2 --timeout 30 'evogym==2.0.0'
fi
echo "EvoGym $("$PY" -c 'import importlib.metadata as m; print(m.version("evogym"))') in $VENV"
echo "$PY"
