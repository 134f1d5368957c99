#!/usr/bin/env bash
# Retrain a model on the GPUs where a machine has them, else on the CPU: never required.
#   scripts/train_gpu.sh --data DIR [--data DIR2] --val DIR --which furniture --out runs/NAME [training.train options]
# One process per CUDA device (torchrun, NCCL), --batch being the global batch; the machine needs
# a CUDA build of the torch in requirements-train.txt (PYTHON=... to use another interpreter).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv-train/bin/python}
n=$("$PY" -c "import torch; print(torch.cuda.device_count() if torch.cuda.is_available() else 0)")
if [ "$n" -gt 0 ]; then
    echo "train_gpu: $n CUDA device(s), $("$PY" -c 'import torch; print(torch.cuda.get_device_name(0))')"
    # the voxelisation runs on the CPU: give each process its share of the cores
    threads=$(( $(nproc) / n > 0 ? $(nproc) / n : 1 ))
    exec "$PY" -m torch.distributed.run --standalone --nnodes 1 --nproc_per_node "$n" \
        -m training.train --device cuda --threads "$threads" "$@"
fi
echo "train_gpu: no CUDA device here; training on the CPU" >&2
exec "$PY" -m training.train --device cpu "$@"
