#!/usr/bin/env bash
# Reproduce the trained models on one GPU, every run side by side (small config unless named):
# the data sets (motion-only, and 64-px rendered crops for the backbone), then
#   dnd, accnet, velnet, noifc, nopct, nopd   the dynamics stage (authors' noise), continued from
#                                             INIT/<name> when that folder exists, else from scratch
#   dnd_mediapipe                             the dynamics stage with the MediaPipe frontend's
#                                             measured noise (--noise mediapipe), from INIT/dnd
#   dnd_paper                                 the paper-size config, from scratch
#   backbone                                  the backbone stage on the rendered crops, its dynamics
#                                             networks those of INIT/dnd (kept as they are)
# Usage: CMU_DIR=... INIT=... [ONLY="dnd_paper nopct ..."] bash scripts/train_all.sh OUT_DIR [EPOCHS] [TIME_LIMIT_S]
# Rendering needs MUJOCO_GL=egl (on the GPU machine: the EGL packages of the device README).
set -u
OUT=${1:?usage: train_all.sh OUT_DIR [EPOCHS] [TIME_LIMIT_S]}; E=${2:-16}; TL=${3:-400}
INIT=${INIT:-/nonexistent}
mkdir -p "$OUT/runs"
cmu=${CMU_DIR:+--cmu "$CMU_DIR"}
# make_data needs no GPU: JAX_PLATFORMS=cpu keeps its processes off the GPU the training runs share
# (on an H100, crop rendering with GPU JAX beside the eight runs ran out of GPU memory, and so did AccNet).
JAX_PLATFORMS=cpu python3 -m experiments.make_data --out "$OUT/data" $cmu --no-render --workers 16 --cameras 8 --overwrite \
  > "$OUT/make_data.log" 2>&1 || { tail "$OUT/make_data.log"; exit 1; }
common="--data $OUT/data --epochs $E --batch-size 64 --time-limit $TL --pd implicit"
want() { [ -z "${ONLY:-}" ] || [[ " $ONLY " == *" $1 "* ]]; }
train() {  # name, then flags
  local name=$1; shift
  want "$name" || return 0
  XLA_PYTHON_CLIENT_MEM_FRACTION=${MEM:-0.08} python3 -m experiments.train "$@" --out "$OUT/runs/$name" \
    > "$OUT/train_$name.log" 2>&1 &
}
init() { [ -d "$INIT/$1" ] && echo "--init $INIT/$1"; }  # INIT/<name>: checkpoint folders
train dnd $common $(init dnd)
train accnet $common --variant accnet $(init accnet)
train velnet $common --variant velnet $(init velnet)
train noifc $common --no-ifc $(init noifc)
train nopct $common --no-pct $(init nopct)
train nopd $common --no-attentive-pd $(init nopd)
train dnd_mediapipe $common --noise mediapipe $(init dnd)
MEM=0.15 train dnd_paper $common --config paper
# The backbone's data (rendered crops) is made while the dynamics runs compile.
if want backbone; then
  JAX_PLATFORMS=cpu MUJOCO_GL=egl python3 -m experiments.make_data --out "$OUT/data_crops" $cmu --crop 64 --workers 12 --cameras 8 \
    --overwrite > "$OUT/make_data_crops.log" 2>&1 || tail "$OUT/make_data_crops.log"
fi
train backbone --stage backbone --data "$OUT/data_crops" --epochs 30 --time-limit $((TL - 60)) --pd implicit $(init dnd)
wait
for n in dnd accnet velnet noifc nopct nopd dnd_mediapipe dnd_paper backbone; do
  want "$n" || continue
  echo "== $n"; tail -c 600 "$OUT/train_$n.log"; echo
done
