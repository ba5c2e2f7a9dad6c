#!/usr/bin/env bash
# The main job: build, start diffclone_server on the shipped default model (models/pour.bin,
# DiffClone trained on the pouring simulation: docs/training.md), then show it working through
# the network: one robot's request, three closed-loop pouring rollouts in the MuJoCo simulation
# (with a video of the first), one pour by the thin robot client (diffclone_robot) driving the
# simulated Panda through its RobotBridge in real time, and a short load test; then keep
# serving until Ctrl-C.
#   MODEL=models/pour.bin          the weights file to serve
#   PORT=50051 METRICS_PORT=9090   where to serve
#   BRIDGE_PORT=50061              where the simulated Panda's RobotBridge listens
#   DEMO_ONCE=1                    stop after the demonstration instead of serving on
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/install_deps.sh
scripts/build.sh
model=${MODEL:-models/pour.bin}
port=${PORT:-50051}
metrics_port=${METRICS_PORT:-9090}
target=localhost:$port
out=build/demo
mkdir -p "$out"

build/server/diffclone_server --weights "$model" --port "$port" --metrics_port "$metrics_port" &
server=$!
bridge=
stop() {
  [[ -n $bridge ]] && kill -TERM "$bridge" 2>/dev/null
  kill -TERM "$server" 2>/dev/null || true
  wait 2>/dev/null || true
}
trap stop EXIT
trap 'exit 0' INT TERM

# Health says SERVING once the model is loaded and warmed up.
for _ in $(seq 300); do
  build/client/diffclone_client health --target "$target" >/dev/null 2>&1 && break
  kill -0 "$server" 2>/dev/null || { echo "demo: the server exited" >&2; exit 1; }
  sleep 0.5
done
build/client/diffclone_client health --target "$target" >/dev/null

echo "== one observation (a simulation camera frame + 7 joints) -> a 16 x 7 action chunk:" >&2
build/client/diffclone_client act --target "$target" --image tests/data/sim/pour_frame.jpg \
  --joints 0.5257,1.3943,-0.1974,-1.954,-0.7723,0.2825,0 --seed 1
echo "== 3 pouring rollouts in closed loop through the server (diffclone_sim eval):" >&2
build/sim_client/diffclone_sim eval --server "$target" --episodes 3 --seed 0 \
  --json "$out/eval.json" --video "$out/rollout0.mp4" >&2
echo "== one pour by diffclone_robot at 100 Hz through the simulated Panda's RobotBridge:" >&2
bridge_port=${BRIDGE_PORT:-50061}
build/sim_client/diffclone_sim bridge --listen "127.0.0.1:$bridge_port" --episodes 1 --seed 0 >&2 &
bridge=$!
build/client/robot/diffclone_robot run --server "$target" --bridge "localhost:$bridge_port" \
  --record_dir "$out/sessions" >&2
wait "$bridge"
bridge=
echo "== 8 robots at once for 10 s (diffclone_loadgen):" >&2
build/client/loadgen/diffclone_loadgen --target "$target" --call Act -c 8 -z 10s \
  --image tests/data/sim/pour_frame.jpg --format text >&2

if [[ ${DEMO_ONCE:-0} == 1 ]]; then exit 0; fi
echo "== serving on $target (metrics: http://localhost:$metrics_port/metrics); Ctrl-C stops" >&2
wait "$server"
