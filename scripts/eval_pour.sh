#!/usr/bin/env bash
# The results table of docs/results.md: the expert and models/pour.bin through the server, 25
# rollouts from seed 0 each, in several sampler settings. JSON per row in OUT_DIR.
#   scripts/eval_pour.sh [OUT_DIR]      (default build/results)
# Environment: MODEL (models/pour.bin), EPISODES (25), PORT (50071).
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-build/results}
model=${MODEL:-models/pour.bin}
episodes=${EPISODES:-25}
port=${PORT:-50071}
mkdir -p "$out"
scripts/build.sh >/dev/null
sim=build/sim_client/diffclone_sim

build/server/diffclone_server --weights "$model" --host 127.0.0.1 --port "$port" \
  --metrics_port -1 > "$out/server.log" 2>&1 &
server=$!
trap 'kill -TERM "$server" 2>/dev/null; wait "$server" 2>/dev/null || true' EXIT

row() {  # name, then diffclone_sim eval arguments
  local name=$1
  shift
  echo "== $name: diffclone_sim eval $*" >&2
  "$sim" eval --episodes "$episodes" --seed 0 --json "$out/$name.json" "$@" | tail -n 6 >&2
}
row expert --expert
row diffclone_ddim10 --server "127.0.0.1:$port" --scheduler ddim --steps 10
row diffclone_ddim16 --server "127.0.0.1:$port" --scheduler ddim --steps 16
row diffclone_ddpm50 --server "127.0.0.1:$port" --scheduler ddpm --steps 50
row diffclone_ddim10_exec16 --server "127.0.0.1:$port" --scheduler ddim --steps 10 \
  --execute_steps 16
echo "JSON results in $out" >&2
