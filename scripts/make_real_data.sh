#!/usr/bin/env bash
# The real-world training sets of docs/training.md, in chunks of 100 clouds per class, so that an
# interrupted run (a session's end) keeps every finished chunk: run it again and it goes on.
#   nice -n 10 scripts/make_real_data.sh [CHUNKS]   (default 16 mixed chunks)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=.venv/bin/python
CHUNKS=${1:-16}
gen() {  # gen DIR ARGS...: one data set, skipped when complete, remade when a run left it half done
  local dir=$1; shift
  if [ -f "$dir/.complete" ]; then return; fi
  rm -rf "$dir"
  "$PY" -m scan_to_cad generate --classes furniture --points 2048 --workers 1 --out "$dir" "$@"
  touch "$dir/.complete"
}
gen data/furn_real_val --count 60 --mode as-scanned --variation 0.5 --realism all --seed 7300
for i in $(seq 0 $((CHUNKS - 1))); do
  gen "data/furn_real_train_$(printf %02d "$i")" --count 100 --mode mixed --variation 0.5 --realism all --seed $((7100 + i))
done
for i in $(seq 0 5); do  # the templates' own world beside it (the plain test set must not lose)
  gen "data/furn_plain_train_$(printf %02d "$i")" --count 100 --mode mixed --seed $((7400 + i))
done
for i in 0 1; do  # fused meshes last: 50x slower to make
  gen "data/furn_real_fused_$(printf %02d "$i")" --count 100 --mode fused --variation 0.5 --seed $((7200 + i))
done
