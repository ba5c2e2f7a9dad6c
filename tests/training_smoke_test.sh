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
# The shipped recipe's departures (docs/training.md) and targets relative to the joints, on
# one thread so that runs are repeatable.
train=("$py" "$src/model/python/train/train_diffclone.py" --demos "$work/demos"
  --embeddings "$work/encoder/embeddings" --down-dims 16,32 --step-embed-dim 16 --n-groups 4
  --max-steps 200 --warmup-steps 20 --batch-size 32 --threads 1 --normalization minmax
  --actions relative --ema-power 0.75 --checkpoint-every 50)
"${train[@]}" --out "$work/ckpt"
for f in Agent.pth policy_stats.pkl hydra.yaml loss.png train_log.json train_state.pth; do
  test -s "$work/ckpt/$f" || { echo "training wrote no $f"; exit 1; }
done
# Stopped at step 120 and resumed (as after an interrupted sitting), the run ends where the
# run straight through did.
"${train[@]}" --out "$work/resumed" --stop-after 120 | tee "$work/stop.log"
grep -q "stopped at step 120/200" "$work/stop.log"
test ! -e "$work/resumed/Agent.pth" || { echo "a stopped run wrote Agent.pth"; exit 1; }
"${train[@]}" --out "$work/resumed" --resume | tee "$work/resume.log"
grep -q "resumed .* at step 120/200" "$work/resume.log"
# A state from other settings is refused, not continued.
if "${train[@]}" --out "$work/resumed" --resume --lr 3e-4 2> "$work/refused.log"; then
  echo "resumed another run's state"; exit 1
fi
grep -q "different run" "$work/refused.log"

export_to() {  # OUT.bin [export.py flags]
  local out=$1
  shift
  "$py" "$src/model/python/export.py" --agent "$work/ckpt/Agent.pth" \
    --stats "$work/ckpt/policy_stats.pkl" --config "$work/ckpt/hydra.yaml" \
    --encoder "$work/encoder/encoder.pth" --resize 64 --crop 64 \
    --out "$out" --dtype f16 --task pour --scheduler ddim --scheduler-steps 4 "$@"
}
export_to "$work/smoke.bin"
export_to "$work/ema32.bin" --dtype f32
export_to "$work/raw32.bin" --dtype f32 --weights raw
"$py" - "$src/model/python" "$work" <<'PY'
import sys
import numpy as np
import torch
sys.path.insert(0, sys.argv[1])
import weights_format
from diffclone_ref import safe_load
work = sys.argv[2]
a = safe_load.load_torch_file(f"{work}/ckpt/Agent.pth")
b = safe_load.load_torch_file(f"{work}/resumed/Agent.pth")
for part in ("decoder", "ema"):
    diff = max((a[part][k] - b[part][k]).abs().max().item() for k in a[part])
    assert diff <= 1e-6, f"resumed run's {part} differs by {diff}"
assert a["ema_updates"] == 200, a["ema_updates"]
meta, _ = weights_format.read(f"{work}/smoke.bin")
assert meta["layout"]["actions"] == "relative", meta["layout"]
assert meta["scheduler"]["clip_sample_range"] == 1.0, meta["scheduler"]
# The file holds the EMA, not the raw weights; --weights raw holds those (f32: exactly).
_, ema_file = weights_format.read(f"{work}/ema32.bin")
_, raw_file = weights_format.read(f"{work}/raw32.bin")
worst_ema = worst_raw = moved = 0.0
for key, ema in a["ema"].items():
    name = "unet." + key[len("model."):]
    want, raw_w = ema.float().numpy(), a["decoder"][key].float().numpy()
    worst_ema = max(worst_ema, float(np.abs(ema_file[name] - want).max()))
    worst_raw = max(worst_raw, float(np.abs(raw_file[name] - raw_w).max()))
    moved = max(moved, float(np.abs(want - raw_w).max()))
assert worst_ema == 0 and worst_raw == 0, (worst_ema, worst_raw)
assert moved > 1e-5, f"the EMA equals the raw weights ({moved})"
print(f"resume: equal; EMA exported exactly, {moved:.3g} at most from the raw weights")
PY

# The frequency representation (--actions dct) through the same hand-offs: a short run,
# exported, served beside the first (its own task name) and asked with an inpainting prefix.
# It also trains on two recordings of episodes' starts, embedded with the frozen encoder: 30
# steps with a frame every 10 hold two whole 16-step chunks each (frames 0 and 10), and with
# the starts' joints and chunks shifted together (--start-shift).
"$build/sim_client/diffclone_sim" record --episodes 2 --seed 700 --horizon 30 --frame_every 10 \
  --out "$work/starts"
"$py" "$src/model/python/train/embed_demos.py" --encoder "$work/encoder" --demos "$work/starts" \
  --out "$work/starts_embeddings" --threads 1
"${train[@]/relative/dct}" --out "$work/dct" --max-steps 40 --start-demos "$work/starts" \
  --start-embeddings "$work/starts_embeddings" --start-frames 2 --start-shift 0.2 > "$work/dct.log"
grep -q "and 2 start episodes (4 samples)" "$work/dct.log" || { cat "$work/dct.log"; exit 1; }
grep -q "start_shift: 0.2" "$work/dct/hydra.yaml" || { cat "$work/dct/hydra.yaml"; exit 1; }
# The first-chunk probe reads the run as export.py does and samples its first frames.
"$py" "$src/model/python/tools/first_chunk_probe.py" "$work/dct" --demos "$work/demos" \
  --embeddings "$work/encoder/embeddings" --frames 0 | tee "$work/probe.log"
grep -q "^frame 0 (3 trajectories): row 0 from its label" "$work/probe.log"
"$py" "$src/model/python/export.py" --agent "$work/dct/Agent.pth" \
  --stats "$work/dct/policy_stats.pkl" --config "$work/dct/hydra.yaml" \
  --encoder "$work/encoder/encoder.pth" --resize 64 --crop 64 --out "$work/dct.bin" \
  --dtype f16 --task pour_dct --scheduler ddim --scheduler-steps 4
"$py" - "$src/model/python" "$work/dct.bin" <<'PY'
import sys
sys.path.insert(0, sys.argv[1])
import weights_format
meta, _ = weights_format.read(sys.argv[2])
assert meta["layout"]["actions"] == "dct", meta["layout"]
PY
start_server "$build" --weights "$work/smoke.bin" --weights "$work/dct.bin"
"$build/sim_client/diffclone_sim" eval --server "127.0.0.1:$port" --model pour_dct \
  --episodes 1 --seed 0 --horizon 24 --json "$work/eval_dct.json"
grep -q '"act_calls": 3' "$work/eval_dct.json" || { cat "$work/eval_dct.json"; exit 1; }
"$build/sim_client/diffclone_sim" eval --server "127.0.0.1:$port" --episodes 1 --seed 0 \
  --horizon 48 --json "$work/eval.json"
"$py" - "$work/eval.json" <<'PY'
import json, sys
r = json.load(open(sys.argv[1]))
assert r["policy"] == "server" and r["model"] == "pour", r
assert r["lengths"] == [48] and r["act_calls"] == 6, r
print("training smoke test: trained, exported, served, evaluated:", r["rewards"], "reward")
PY
