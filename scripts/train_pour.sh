#!/usr/bin/env bash
# Reproduces models/pour.bin from nothing but this repository, on the CPU (docs/training.md):
#   1. the simulation's expert records demonstrations (seeds 1000-1199, never evaluated on);
#   1b. with STARTS=N, the expert also records the first 96 steps of N more episodes (seeds
#      20000 on), whose whole chunks join the U-Net's training split: many more start poses;
#   2. the visual encoder (ResNet-18 at base width 32, spatial-softmax keypoints) is trained on
#      their frames, frozen, and embeds every frame;
#   3. DiffClone's U-Net is trained on the embeddings and joint positions (the shipped recipe:
#      min-max normalization, an EMA of the weights, 10,000 steps; docs/training.md);
#   4. the checkpoints are exported to one f16 weights file.
#   scripts/train_pour.sh [WORK_DIR] [OUT.bin]     (defaults: build/train_pour, models/pour.bin)
# Resumable: rerun the same command after a stop (Ctrl-C, a reboot) and it goes on where it
# was. Finished stages are kept (demos/, encoder/, starts_N/ and its embeddings), the U-Net continues from
# WORK_DIR/diffclone/train_state.pth (written every 500 steps and on SIGINT/SIGTERM) to the
# same result as one sitting.
# Environment: EPISODES (200), STARTS (0), ENCODER_EPOCHS (2), STEPS (U-Net steps, 10000),
#   RECIPE (shipped | original: DiffClone's z-scores, absolute targets, raw weights | dct: the
#   shipped one with the chunk's DCT coefficients as the U-Net's rows, docs/training.md).
set -euo pipefail
cd "$(dirname "$0")/.."
work=${1:-build/train_pour}
out=${2:-models/pour.bin}
episodes=${EPISODES:-200}
py=/usr/bin/python3
case ${RECIPE:-shipped} in
  shipped) recipe=(--normalization minmax --actions absolute --ema-power 0.75) ;;
  original) recipe=(--normalization zscore --actions absolute --ema-power 0) ;;
  dct) recipe=(--normalization minmax --actions dct --ema-power 0.75) ;;
  *) echo "train_pour.sh: RECIPE=$RECIPE is not shipped, original or dct" >&2; exit 2 ;;
esac
scripts/build.sh >/dev/null
mkdir -p "$work" "$(dirname "$out")"
start=$(date +%s)

if [[ ! -f $work/demos/dataset.json ]]; then
  rm -rf "$work/demos"  # A recording cut short: start it again.
  build/sim_client/diffclone_sim record --episodes "$episodes" --seed 1000 --frame_every 4 \
    --out "$work/demos"
fi
if [[ ! -f $work/encoder/encoder_report.json ]]; then  # Written last.
  "$py" model/python/train/train_encoder.py --demos "$work/demos" --out "$work/encoder" \
    --objective tank --width 32 --keypoints 32 --resize 128 --crop 128 \
    --epochs "${ENCODER_EPOCHS:-2}" --frame-stride 2 --batch-size 64 --threads 2
fi
starts=()
if (( ${STARTS:-0} > 0 )); then
  st=$work/starts_$STARTS  # One folder per count: another STARTS records its own.
  if [[ ! -f $st/dataset.json ]]; then
    rm -rf "$st"
    build/sim_client/diffclone_sim record --episodes "$STARTS" --seed 20000 --horizon 96 \
      --frame_every 4 --out "$st"
  fi
  # The embeddings are the encoder's and the recording's: made again when either is newer.
  if [[ ! -d ${st}_embeddings || $work/encoder/encoder.pth -nt ${st}_embeddings ||
        $st/dataset.json -nt ${st}_embeddings ]]; then
    rm -rf "${st}_embeddings" "${st}_embeddings.tmp"
    "$py" model/python/train/embed_demos.py --encoder "$work/encoder" --demos "$st" \
      --out "${st}_embeddings.tmp" --threads 2
    mv "${st}_embeddings.tmp" "${st}_embeddings"
  fi
  starts=(--start-demos "$st" --start-embeddings "${st}_embeddings")
fi
"$py" model/python/train/train_diffclone.py --demos "$work/demos" \
  --embeddings "$work/encoder/embeddings" --out "$work/diffclone" --down-dims 64,128,256 \
  --step-embed-dim 64 --max-steps "${STEPS:-10000}" --threads 1 "${recipe[@]}" "${starts[@]}" \
  --resume
if [[ ! -f $work/diffclone/Agent.pth || $work/diffclone/train_state.pth -nt $work/diffclone/Agent.pth ]]; then
  echo "train_pour.sh: the U-Net stopped before its last step; rerun to continue" >&2
  exit 1
fi
"$py" model/python/export.py --agent "$work/diffclone/Agent.pth" \
  --stats "$work/diffclone/policy_stats.pkl" --config "$work/diffclone/hydra.yaml" \
  --encoder "$work/encoder/encoder.pth" --resize 128 --crop 128 --dtype f16 --task pour \
  --name diffclone-pour --scheduler ddim --scheduler-steps 10 --out "$out"
echo "train_pour.sh: wrote $out in $(( ($(date +%s) - start) / 60 )) min"
