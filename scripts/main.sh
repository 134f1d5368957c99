#!/usr/bin/env bash
# The main command: set up, then reconstruct the bundled synthetic room.
# Result: out/room.blend (open it in Blender 5.0), out/room.glb (fitted models, for a game
# engine / WebXR), out/room.json (report, schema in README.md), out/room.png (preview).
# Extra arguments go to the reconstruct command (e.g. --no-refine, --model furniture).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
./scripts/setup.sh --no-train
if [ -f samples/room.ply ] && { [ -f onnx/furniture.onnx ] || [ -f onnx/robot.onnx ]; }; then
  .venv/bin/python -m scan_to_cad reconstruct samples/room.ply -o out/room.blend \
    --glb out/room.glb --report out/room.json --render out/room.png "$@"
else
  # Until the bundled room and a trained model (onnx/furniture.onnx) are both in place.
  echo "main.sh: samples/room.ply or a trained model (onnx/furniture.onnx) missing; importing the sample scan only" >&2
  .venv/bin/python -m scan_to_cad import samples/sample_scan.ply -o out/scene.blend
fi
