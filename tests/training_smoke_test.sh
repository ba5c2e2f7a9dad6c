#!/usr/bin/env bash
# The whole training pipeline, small: record demonstrations with the simulation's expert, train a
# tiny encoder and a tiny DiffClone for a few hundred steps, export the checkpoints with the real
# exporter, serve the file with diffclone_server and drive one short closed-loop episode
# through it. Proves every hand-off (file formats, metadata, shapes), not the policy's quality.
#   training_smoke_test.sh BUILD_DIR PYTHON
set -euo pipefail
build=$1
py=$2
src=$(cd "$(dirname "$0")/.." && pwd)
# shellcheck source=tests/smoke_server.sh
source "$src/tests/smoke_server.sh"

"$build/sim_client/diffclone_sim" record --episodes 3 --seed 500 --frame_every 10 \
  --out "$work/demos"
"$py" "$src/model/python/train/train_encoder.py" --demos "$work/demos" --out "$work/encoder" \
  --objective tank --width 8 --keypoints 4 --resize 64 --crop 64 --epochs 2 --batch-size 32
"$py" "$src/model/python/train/train_diffclone.py" --demos "$work/demos" \
  --embeddings "$work/encoder/embeddings" --out "$work/ckpt" --down-dims 16,32 \
  --step-embed-dim 16 --n-groups 4 --max-steps 200 --warmup-steps 20 --batch-size 32
for f in Agent.pth policy_stats.pkl hydra.yaml loss.png train_log.json; do
  test -s "$work/ckpt/$f" || { echo "training wrote no $f"; exit 1; }
done
"$py" "$src/model/python/export.py" --agent "$work/ckpt/Agent.pth" \
  --stats "$work/ckpt/policy_stats.pkl" --config "$work/ckpt/hydra.yaml" \
  --encoder "$work/encoder/encoder.pth" --resize 64 --crop 64 \
  --out "$work/smoke.bin" --dtype f16 --task pour --scheduler ddim --scheduler-steps 4

start_server "$build" --weights "$work/smoke.bin"
"$build/sim_client/diffclone_sim" eval --server "127.0.0.1:$port" --episodes 1 --seed 0 \
  --horizon 48 --json "$work/eval.json"
"$py" - "$work/eval.json" <<'PY'
import json, sys
r = json.load(open(sys.argv[1]))
assert r["policy"] == "server" and r["model"] == "pour", r
assert r["lengths"] == [48] and r["act_calls"] == 6, r
print("training smoke test: trained, exported, served, evaluated:", r["rewards"], "reward")
PY
