#!/usr/bin/env bash
# The results table of docs/results.md: the expert and models/pour.bin through the server, 25
# rollouts from each seed range, in several sampler settings, with the smoothness of what the
# policy returned (the largest joint change between consecutive chunk rows: median, p99, max)
# and of the commanded targets, with the share of ticks on which they were beyond a Franka limit
# (unfiltered), and how far each episode's first target lies from its start pose. JSON per row
# and seed range in OUT_DIR, the table on stdout.
#   scripts/eval_pour.sh [OUT_DIR]      (default build/results)
# Environment: MODEL (models/pour.bin), EPISODES (25), SEEDS ("0 500"), PORT (50071),
#   ROWS (names from the list below; default all but `default`, the model's own settings,
#   which is the row of the baselines: ROWS=default).
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-build/results}
model=${MODEL:-models/pour.bin}
episodes=${EPISODES:-25}
seeds=${SEEDS:-0 500}
port=${PORT:-50071}
mkdir -p "$out"
scripts/build.sh >/dev/null
sim=build/sim_client/diffclone_sim

build/server/diffclone_server --weights "$model" --host 127.0.0.1 --port "$port" \
  --metrics_port -1 > "$out/server.log" 2>&1 &
server=$!
trap 'kill -TERM "$server" 2>/dev/null; wait "$server" 2>/dev/null || true' EXIT

declare -A args=(
  [expert]="--expert"
  [default]=""  # The model's own defaults (BC and VINN have no sampler).
  [ddim10]="--scheduler ddim --steps 10"
  [ddim10_none]="--scheduler ddim --steps 10 --continuation none"
  [ddim10_eta1]="--scheduler ddim --steps 10 --eta 1"
  [ddim20]="--scheduler ddim --steps 20"
  [ddpm50]="--scheduler ddpm --steps 50"
  [ddim10_exec16]="--scheduler ddim --steps 10 --execute_steps 16"
  # The arm runs 3 more rows while each call is computed, as on a robot at ~15 ms a call:
  # inpainting's hard rows and its bend at every switch, still reproducible.
  [ddim10_ask3]="--scheduler ddim --steps 10 --ask_early_steps 3"
)
order=(expert default ddim10 ddim10_none ddim10_eta1 ddim20 ddpm50 ddim10_exec16 ddim10_ask3)
# shellcheck disable=SC2206
rows=(${ROWS:-${order[@]/default/}})
for name in "${rows[@]}"; do
  [[ -n ${args[$name]+x} ]] || { echo "eval_pour.sh: no row '$name' (${order[*]})" >&2; exit 2; }
  for seed in $seeds; do
    server_args=(--server "127.0.0.1:$port")
    [[ $name == expert ]] && server_args=()
    echo "== $name, seeds $seed+: diffclone_sim eval ${args[$name]}" >&2
    # shellcheck disable=SC2086
    "$sim" eval "${server_args[@]}" --episodes "$episodes" --seed "$seed" \
      --json "$out/${name}_s$seed.json" ${args[$name]} | tail -n 4 >&2
  done
done
/usr/bin/python3 - "$out" "${rows[@]}" <<'PY'
import glob
import json
import sys

out, rows = sys.argv[1], sys.argv[2:]


def steps(r, key):
    z = r[key]
    return "-" if not z["count"] else f"{z['p50']:.4f} / {z['p99']:.4f} / {z['max']:.4f}"


def over_limits(r):
    m = r.get("commanded_motion")  # The unfiltered targets (sim_client/eval_report.h).
    if not m or not m["ticks"]:
        return "-"
    return f"{100 * m['limit_exceeded_ticks'] / m['ticks']:.2f}%"


def start_offset(r):
    z = r.get("start_offset")  # Per episode: the first chunk's jump from the arm.
    return "-" if not z or not z["count"] else f"{z['p50']:.3f} / {z['max']:.3f}"


print("| row | seeds | mean reward | success | all poured | Act p50 / p95 ms "
      "| chunk row step p50 / p99 / max rad | target step p50 / p99 / max rad "
      "| ticks over Franka limits | first target from the start pose p50 / max rad |")
print("|---|---|---|---|---|---|---|---|---|---|")
for name in rows:
    paths = glob.glob(f"{out}/{name}_s*.json")
    for path in sorted(paths, key=lambda p: int(p.rsplit("_s", 1)[1][:-len(".json")])):
        r = json.load(open(path))
        first = r["seeds"][0] if r["seeds"] else 0
        lat = r["act_latency_ms"]
        latency = f"{lat['p50']:.1f} / {lat['p95']:.1f}" if r["act_calls"] else "-"
        print(f"| {name} | {first}-{first + r['rollouts'] - 1} | {r['mean_reward']:.2f} "
              f"| {100 * r['success_rate']:.0f}% | {100 * r['full_rate']:.0f}% | {latency} "
              f"| {steps(r, 'chunk_row_step')} | {steps(r, 'target_step')} "
              f"| {over_limits(r)} | {start_offset(r)} |")
PY
