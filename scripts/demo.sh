#!/usr/bin/env bash
# The main job: build, make the default model, start diffclone_server on it, show one robot's
# request and a short load test through the network, then keep serving until Ctrl-C.
#
# The default model is a full-size DiffClone (ResNet-50 + 94.7M-parameter U-Net, bf16
# weights) with random weights in DiffClone's own checkpoint formats, converted by the real
# exporter; models/pour.bin, trained on the simulation, replaces it when issue 5 lands.
#   PORT=50051 METRICS_PORT=9090   where to serve
#   DEMO_ONCE=1                    stop after the demonstration instead of serving on
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/install_deps.sh
scripts/build.sh
model_dir=build/testdata/full  # shared with the tests: made once
/usr/bin/python3 model/python/make_parity_fixtures.py --size full --out "$model_dir" \
  --photos tests/data/photos >&2
port=${PORT:-50051}
metrics_port=${METRICS_PORT:-9090}
target=localhost:$port

build/server/diffclone_server --weights "$model_dir/model_bf16.bin" --port "$port" \
  --metrics_port "$metrics_port" &
server=$!
stop() { kill -TERM "$server" 2>/dev/null || true; wait "$server" 2>/dev/null || true; }
trap stop EXIT
trap 'exit 0' INT TERM

# Health says SERVING once the model is loaded and warmed up.
for _ in $(seq 300); do
  build/client/diffclone_client health --target "$target" >/dev/null 2>&1 && break
  kill -0 "$server" 2>/dev/null || { echo "demo: the server exited" >&2; exit 1; }
  sleep 0.5
done
build/client/diffclone_client health --target "$target" >/dev/null

echo "== one observation (camera frame + 7 joints) -> a 16 x 7 action chunk, DDIM-10:" >&2
build/client/diffclone_client act --target "$target" --image tests/data/photos/rocket.jpg \
  --joints 0.0,-0.3,0.0,-2.2,0.0,2.0,0.8 --scheduler ddim --steps 10 --seed 1
echo "== 8 robots at once for 10 s (diffclone_loadgen):" >&2
build/client/loadgen/diffclone_loadgen --target "$target" --call Act -c 8 -z 10s \
  --image tests/data/photos/rocket.jpg --scheduler ddim --steps 10 --format text >&2

if [[ ${DEMO_ONCE:-0} == 1 ]]; then exit 0; fi
echo "== serving on $target (metrics: http://localhost:$metrics_port/metrics); Ctrl-C stops" >&2
wait "$server"
