#!/usr/bin/env bash
# Reproduces models/pour.bin from nothing but this repository, on the CPU (docs/training.md):
#   1. the simulation's expert records demonstrations (seeds 1000-1199, never evaluated on);
#   2. the visual encoder (ResNet-18 at base width 32, spatial-softmax keypoints) is trained on
#      their frames, frozen, and embeds every frame;
#   3. DiffClone's U-Net is trained on the embeddings and joint positions with the paper's recipe;
#   4. the checkpoints are exported to one f16 weights file.
#   scripts/train_pour.sh [WORK_DIR] [OUT.bin]     (defaults: build/train_pour, models/pour.bin)
# Environment: EPISODES (200), ENCODER_EPOCHS (2), STEPS (U-Net steps, 6000).
set -euo pipefail
cd "$(dirname "$0")/.."
work=${1:-build/train_pour}
out=${2:-models/pour.bin}
episodes=${EPISODES:-200}
py=/usr/bin/python3
scripts/build.sh >/dev/null
mkdir -p "$work" "$(dirname "$out")"
start=$(date +%s)

if [[ ! -f $work/demos/dataset.json ]]; then
  build/sim_client/diffclone_sim record --episodes "$episodes" --seed 1000 --frame_every 4 \
    --out "$work/demos"
fi
"$py" model/python/train/train_encoder.py --demos "$work/demos" --out "$work/encoder" \
  --objective tank --width 32 --keypoints 32 --resize 128 --crop 128 \
  --epochs "${ENCODER_EPOCHS:-2}" --frame-stride 2 --batch-size 64 --threads 2
"$py" model/python/train/train_diffclone.py --demos "$work/demos" \
  --embeddings "$work/encoder/embeddings" --out "$work/diffclone" --down-dims 64,128,256 \
  --step-embed-dim 64 --max-steps "${STEPS:-6000}" --threads 1
"$py" model/python/export.py --agent "$work/diffclone/Agent.pth" \
  --stats "$work/diffclone/policy_stats.pkl" --config "$work/diffclone/hydra.yaml" \
  --encoder "$work/encoder/encoder.pth" --resize 128 --crop 128 --dtype f16 --task pour \
  --name diffclone-pour --scheduler ddim --scheduler-steps 10 --out "$out"
echo "train_pour.sh: wrote $out in $(( ($(date +%s) - start) / 60 )) min"
