#!/usr/bin/env bash
# The main command: set up, then run the main job on the bundled sample scan.
# Result: out/scene.blend (open it in Blender 5.0).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
./scripts/setup.sh --no-train
.venv/bin/python -m scan_to_cad import samples/sample_scan.ply -o out/scene.blend "$@"
