#!/usr/bin/env bash
# Creates the virtualenv for the PyTorch twin benchmark (idempotent).
#   bash bench/torch_twin/setup.sh            # venv at /work/torch-venv
#   TORCH_VENV=/some/dir bash bench/torch_twin/setup.sh
# Tries the CPU-only wheel index first (about 200 MB); where only PyPI is
# reachable it falls back to PyPI's `torch`, which drags in the CUDA runtime
# wheels (about 5 GB installed) but runs on CPU all the same.
set -euo pipefail

VENV="${TORCH_VENV:-/work/torch-venv}"
PY="$VENV/bin/python"

if [ ! -x "$PY" ]; then
    python3 -m venv "$VENV"
fi

if "$PY" -c 'import torch, numpy' 2>/dev/null; then
    echo "torch already installed: $("$PY" -c 'import torch; print(torch.__version__)') in $VENV"
    exit 0
fi

"$PY" -m pip install --quiet --upgrade pip
# numpy only silences torch's "Failed to initialize NumPy" warning.
if ! "$PY" -m pip install --retries 0 --timeout 15 torch \
        --index-url https://download.pytorch.org/whl/cpu; then
    echo "CPU wheel index unreachable; installing torch from PyPI" >&2
    "$PY" -m pip install torch
fi
"$PY" -m pip install --quiet numpy
echo "installed torch $("$PY" -c 'import torch; print(torch.__version__)') in $VENV"
