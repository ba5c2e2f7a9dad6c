#!/usr/bin/env bash
# The baselines' pipeline end to end, small (docs/baselines.md): record demonstrations, train a
# tiny encoder, train BC and build VINN on its embeddings, export both with the real exporter,
# serve them side by side with diffclone_server and drive one short closed-loop episode through
# each, with the sampling flags a diffusion client sends (ignored). Proves the hand-offs, not
# the policies' quality.
#   baselines_smoke_test.sh BUILD_DIR PYTHON
set -euo pipefail
build=$1
py=$2
src=$(cd "$(dirname "$0")/.." && pwd)
# shellcheck source=tests/smoke_server.sh
source "$src/tests/smoke_server.sh"

"$build/sim_client/diffclone_sim" record --episodes 3 --seed 600 --frame_every 10 \
  --out "$work/demos"
"$py" "$src/model/python/train/train_encoder.py" --demos "$work/demos" --out "$work/encoder" \
  --objective tank --width 8 --keypoints 4 --resize 64 --crop 64 --epochs 2 --batch-size 32
# BC also trains on a recording of one episode's start (3 whole 16-step chunks in 40 steps).
"$build/sim_client/diffclone_sim" record --episodes 1 --seed 650 --horizon 40 --frame_every 10 \
  --out "$work/starts"
"$py" "$src/model/python/train/embed_demos.py" --encoder "$work/encoder" --demos "$work/starts" \
  --out "$work/starts_embeddings" --threads 1
"$py" "$src/model/python/train/train_bc.py" --demos "$work/demos" \
  --embeddings "$work/encoder/embeddings" --out "$work/bc" --hidden-dims 32,32 \
  --max-steps 100 --warmup-steps 10 --batch-size 32 --threads 1 \
  --start-demos "$work/starts" --start-embeddings "$work/starts_embeddings" | tee "$work/bc.log"
grep -q "and 1 start episodes (3 samples)" "$work/bc.log" || { echo "BC left out the start recording"; exit 1; }
"$py" "$src/model/python/train/build_vinn.py" --demos "$work/demos" \
  --embeddings "$work/encoder/embeddings" --out "$work/vinn" --k 3 --report-k 1,3 --threads 1
for f in bc/bc.pth bc/loss.png bc/train_log.json vinn/vinn.pth vinn/vinn_log.json; do
  test -s "$work/$f" || { echo "no $f written"; exit 1; }
done
for kind in bc vinn; do
  "$py" "$src/model/python/export.py" "--$kind" "$work/$kind/$kind.pth" \
    --encoder "$work/encoder/encoder.pth" --resize 64 --crop 64 --dtype f16 \
    --task "pour_$kind" --out "$work/$kind.bin"
done

start_server "$build" --weights "$work/bc.bin" --weights "$work/vinn.bin"
for kind in bc vinn; do
  "$build/sim_client/diffclone_sim" eval --server "127.0.0.1:$port" --model "pour_$kind" \
    --episodes 1 --seed 0 --horizon 48 --scheduler ddim --steps 4 --policy_seed 3 \
    --json "$work/eval_$kind.json"
  "$py" - "$work/eval_$kind.json" "pour_$kind" <<'PY'
import json, sys
r = json.load(open(sys.argv[1]))
assert r["policy"] == "server" and r["model"] == sys.argv[2], r
assert r["lengths"] == [48] and r["act_calls"] == 6, r
print(f"baselines smoke test: {sys.argv[2]} trained, exported, served, evaluated:",
      r["rewards"], "reward")
PY
done
