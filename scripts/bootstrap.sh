#!/usr/bin/env bash
# Idempotent set-up: a virtual environment in .venv holding exactly the versions of the lock
# (requirements.txt, with hashes; requirements-torch.txt), the package installed editable.
# Re-running does nothing unless pyproject.toml or the lock changed. docs/lock.md says
# how the lock is made and moved (`make lock`).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
stamp=.venv/.unrest-installed
want=$(cat pyproject.toml requirements.txt requirements-torch.txt | sha256sum | cut -d' ' -f1)
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then
  exit 0
fi
# Everything but torch, each file checked against the lock's hashes; --no-deps because the lock
# is the whole closure (pip itself included).
.venv/bin/python -m pip install -q --require-hashes --no-deps -r requirements.txt
# torch apart: one version, two builds. Without an NVIDIA GPU the CPU build (2.13.0+cpu, from
# the local wheel directory where pip is configured with one); with one, PyPI's CUDA build,
# whose nvidia-* and triton dependencies its own metadata pins exactly.
if command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L >/dev/null 2>&1; then
  torch_pin=$(grep -E '^torch==' requirements-torch.txt)
  .venv/bin/python -m pip install -q "$torch_pin,!=${torch_pin#torch==}+cpu"
else
  .venv/bin/python -m pip install -q -r requirements-torch.txt
fi
# The package itself, built with the lock's setuptools rather than a fresh download.
.venv/bin/python -m pip install -q --no-deps --no-build-isolation -e .
.venv/bin/python scripts/check_lock.py --installed
echo "$want" > "$stamp"
