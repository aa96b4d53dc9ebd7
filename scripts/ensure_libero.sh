#!/usr/bin/env bash
# LIBERO-Long (suites/libero.py): libero 0.1.1 and robosuite 1.4.0, then LIBERO's assets, verified.
# Both packages go in with --no-deps: their declared requirements would pull robomimic, hydra, wandb,
# opencv-python and (bddl 1.0.1) jupytext, none of which the suite imports.  What it does import is the
# `libero` extra of pyproject.toml (numba, opencv-python-headless, easydict, future, termcolor, h5py), installed
# with `make setup`.  Versions come from constraints.txt.  Idempotent: `make libero` runs it again.
set -euo pipefail
PY=${1:-python3}
cd "$(dirname "$0")/.."
"$PY" -m pip install -q -c constraints.txt --no-deps robosuite libero bddl
"$PY" -m bench.libero_assets
