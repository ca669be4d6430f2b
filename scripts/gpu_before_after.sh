#!/bin/bash
# On the GPU machine (device README: a plain copy of the tree, carried wheels in .whl): the
# benchmark's batch-1 and batched rollout, before and after a change, on the same machine, then
# the rollout's fwd+bwd rows at batch 1 and 256 of the current tree (when over 60 s are left).
# BEFORE (default old/) holds a plain copy of the earlier commit's tree: `git archive <commit> |
# tar -x -C old`. JSONs under $OUT; TOTAL_S bounds the whole (the last command gets what is
# left). EXTRA: an optional command run after the A/B (e.g. infer's one-window benchmark),
# T_EXTRA seconds at most, the last EXTRA_TAIL lines of its output kept. AFTER_FIRST=1 runs the current tree first; AFTER_FLAGS
# replaces its --profile (AFTER_FLAGS= for none).
source scripts/gpu_setup.sh || exit 1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
T0=$(date +%s)
left() { echo $(( ${TOTAL_S:-580} - ($(date +%s) - T0) )); }
AB="--config small --no-model --batch-sizes 1,16384 --no-grad --no-variants --no-breakdown --repeats 10 --budget-s 2 --peers=${PEERS:-}"
before() {
  ( cd "${BEFORE:-old}" && PYTHONPATH=/tmp/site:$PWD timeout ${T_AB:-150} python3 -m experiments.benchmark $AB --out "$OUT/gpu-before.json" 2>&1 | tail -22 )
  echo "[$(( $(date +%s) - T0 )) s] before done"
}
after() {
  timeout $(( ${T_AB:-150} + 10 )) python3 -m experiments.benchmark $AB ${AFTER_FLAGS---profile} --out "$OUT/gpu-after.json" 2>&1 | tail -30
  echo "[$(( $(date +%s) - T0 )) s] after done"
}
# AFTER_FIRST=1: the current tree first (a call cut short still has its figures)
if [ -n "$AFTER_FIRST" ]; then after; before; else before; after; fi
if [ -n "$EXTRA" ]; then
  timeout ${T_EXTRA:-60} bash -c "$EXTRA" 2>&1 | tail -${EXTRA_TAIL:-3}
  echo "[$(( $(date +%s) - T0 )) s] extra done"
fi
# the fwd+bwd rows need ≈ 160 s (two compiles); skipped with less left (timeout 0 would mean none)
if [ "$(left)" -gt 60 ]; then
  timeout $(( $(left) - 5 )) python3 -m experiments.benchmark --config small --no-model --batch-sizes 1 --grad-batch-sizes 1,256 --no-variants --no-breakdown --peers "" --repeats 10 --budget-s 2 --out "$OUT/gpu-after-grad.json" 2>&1 | tail -25
  echo "[$(( $(date +%s) - T0 )) s] fwd+bwd done"
else
  echo "[$(( $(date +%s) - T0 )) s] fwd+bwd skipped: $(left) s left"
fi
