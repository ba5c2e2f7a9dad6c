#!/usr/bin/env bash
# Simulated Pandas in real time against one server (diffclone_sim fleet): a Markdown table per
# setting of success, tick sources, safety-filter interventions, commanded motion against the
# Franka limits, the step at chunk switches and Act latency. Prints figures, asserts nothing;
# everything (server, harness, rendering) shares this machine.
#
#   bench/fleet_bench.sh [OUT_DIR]                 the grid of docs/results.md, "A fleet in real time"
#   ROBOTS="1 2 4" SAMPLERS="ddim:10" CONTINUATIONS="none inpaint" bench/fleet_bench.sh
#   BATCHING="request step" ROBOTS="4 8 12" SAMPLERS=ddpm:50 CONTINUATIONS=inpaint LATENCIES=0 \
#     bench/fleet_bench.sh     the server's two batching modes, one after the other, in one run
# Environment: MODEL (models/pour.bin), EPISODES (per robot, 2), SEED (0), ROBOTS ("1 2 4 8"),
# SAMPLERS ("ddim:10 ddpm:50"), CONTINUATIONS ("none blend inpaint"), LATENCIES (extra ms at
# N = 1, "0 100 300"), MOTION_LIMITS (franka, as diffclone_sim; velocity: the old filter),
# FLEET_FLAGS (more diffclone_sim fleet flags), BATCHING (the server's --batching modes,
# "step"; several: one server each, the runs named after the mode), SERVER_FLAGS, PORT (50181).
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-build/fleet_bench}
model=${MODEL:-models/pour.bin}
episodes=${EPISODES:-2}
seed=${SEED:-0}
robots=${ROBOTS:-1 2 4 8}
samplers=${SAMPLERS:-ddim:10 ddpm:50}
continuations=${CONTINUATIONS:-none blend inpaint}
latencies=${LATENCIES:-0 100 300}
limits=${MOTION_LIMITS:-franka}
port=${PORT:-50181}
batchings=${BATCHING:-step}
mkdir -p "$out"
sim=build/sim_client/diffclone_sim
# shellcheck source=bench/bench_lib.sh
source bench/bench_lib.sh
trap bench_stop_server EXIT
prefix=

run() {  # name, then diffclone_sim fleet arguments
  local name=$prefix$1
  shift
  echo "== $name: diffclone_sim fleet $*" >&2
  # shellcheck disable=SC2086
  "$sim" fleet --server "127.0.0.1:$port" --episodes "$episodes" --seed "$seed" \
    --motion_limits "$limits" --json "$out/$name.json" ${FLEET_FLAGS:-} "$@" >"$out/$name.txt" 2>&1 ||
    echo "   failed: see $out/$name.txt" >&2
}

for batching in $batchings; do
# shellcheck disable=SC2086
bench_start_server "$port" --weights "$model" --batching "$batching" ${SERVER_FLAGS:-} \
  2>"$out/server_$batching.log"
[[ $batchings == *" "* ]] && prefix="${batching}_"
for s in $samplers; do
  scheduler=${s%%:*} steps=${s##*:}
  run "lockstep_${scheduler}${steps}" --robots 1 --lockstep --scheduler "$scheduler" \
    --steps "$steps" --continuation none
  for c in $continuations; do
    for n in $robots; do
      run "${scheduler}${steps}_${c}_n${n}" --robots "$n" --scheduler "$scheduler" \
        --steps "$steps" --continuation "$c"
    done
  done
done
first=${samplers%% *}
for c in $continuations; do
  for ms in $latencies; do
    [[ $ms == 0 ]] && continue
    run "${first%%:*}${first##*:}_${c}_n1_plus${ms}ms" --robots 1 --scheduler "${first%%:*}" \
      --steps "${first##*:}" --continuation "$c" --extra_latency_ms "$ms"
  done
done
bench_stop_server
done

echo "CPU: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2), $(nproc) vCPUs; model $model;" \
  "$episodes episodes per robot from seed $seed; filter: $limits; batching: $batchings"
/usr/bin/python3 - "$out" <<'EOF'
import glob, json, os, sys
out = sys.argv[1]
limits = [15, 7.5, 10, 12.5, 15, 20, 20]
print("| run | robots | episodes | success | all poured | mean reward | held % | overrun % |"
      " filter changed % | switch p99 rad | within p99 rad | max acc / limit | Act p50 ms |"
      " Act p99 ms | missed ticks | CPU ms/tick |")
print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
for path in sorted(glob.glob(os.path.join(out, "*.json")), key=os.path.getmtime):
    r = json.load(open(path))
    ticks = max(r.get("ticks", 0), 1)
    acc = r.get("max_acceleration") or [0] * 7
    ratio = max(a / l for a, l in zip(acc, limits))
    lat = r.get("act_latency_ms", {})
    print(f"| {os.path.basename(path)[:-5]} | {r['robots']} | {len(r.get('rewards', []))} |"
          f" {100 * r['success_rate']:.0f}% | {100 * r['full_rate']:.0f}% | {r['mean_reward']:.1f} |"
          f" {100 * r.get('held_ticks', 0) / ticks:.1f} | {100 * r.get('overrun_ticks', 0) / ticks:.1f} |"
          f" {100 * r['filter_changed_fraction']:.1f} | {r['switch_step_p99']:.4f} |"
          f" {r['within_step_p99']:.4f} | {ratio:.2f} | {lat.get('p50', 0):.0f} |"
          f" {lat.get('p99', 0):.0f} | {r['harness_missed_ticks']} |"
          f" {r.get('cpu_ms_per_tick', 0):.2f} |")
EOF
