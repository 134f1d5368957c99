#!/usr/bin/env bash
# The detail stages of a new furniture network, as the shipped ones were made (docs/training.md), beside it.
# Idempotent: every data set and cache is kept in data/ and reused by a rerun. Usage: retrain_stages.sh MODEL.onnx
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
M=${1:?model}; W=${WORKERS:-1}
export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1
echo "== $(date -u +%H:%M) pair stage Table_1/Table_5"
.venv-train/bin/python -m training.train_detail --model "$M" --count 10000 --workers $W
echo "== $(date -u +%H:%M) pair stage Chair_1/Chair_3"
.venv-train/bin/python -m training.train_detail --model "$M" --pair Chair_1,Chair_3 --pipeline-room-seed 340000 \
    --pipeline-room-seed 341000 --rooms 400 --pair-val-seed 342000 --pair-val-seed 342100 --room-val-rooms 100 --workers $W
echo "== $(date -u +%H:%M) parameter stage"
.venv-train/bin/python -m training.train_detail --model "$M" --params --seed 47 --seed 51 --seed 53 \
    --room-seed 300000 --room-seed 310000 --room-seed 330000 --room-val-seed 320000 \
    --pipeline-room-seed 300000 --pipeline-room-seed 310000 --pipeline-room-seed 330000 \
    --pipeline-room-val-seed 320000 --workers $W
echo "== $(date -u +%H:%M) done"
