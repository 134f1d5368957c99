#!/usr/bin/env bash
# The test command: set up, then run the whole test suite (add-on tests on the bpy
# module in .venv, training tests in .venv-train).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
./scripts/setup.sh
.venv/bin/python -m pytest tests -q "$@"
if [ -d training/tests ]; then
  .venv-train/bin/python -m pytest training/tests -q
fi
