#!/usr/bin/env bash
# The model-core benchmark: this project and PyTorch on the same full-size weights (random,
# DiffClone's architecture), in one run, as a markdown table with the ratios.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/install_deps.sh
scripts/build.sh
fixtures=build/testdata/full
/usr/bin/python3 model/python/make_parity_fixtures.py --size full --out "$fixtures" \
  --photos tests/data/photos
out=$(mktemp -d)
echo "CPU: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2), $(nproc) vCPUs" >&2
build/bench/model_bench --weights "$fixtures/model.bin" --bf16 --json "$@" > "$out/f32.json"
build/bench/model_bench --weights "$fixtures/model_bf16.bin" --json "$@" > "$out/bf16.json"
# PyTorch at its best here: Debian's torch runs OpenMP threads and OpenBLAS's own pthreads,
# which oversubscribe 2 vCPUs. Measure one thread, and two OpenMP threads with a single-threaded
# OpenBLAS; each row takes the faster.
/usr/bin/python3 bench/torch_bench.py --checkpoints "$fixtures/checkpoints" --threads 1 \
  > "$out/torch1.json"
OPENBLAS_NUM_THREADS=1 /usr/bin/python3 bench/torch_bench.py --checkpoints "$fixtures/checkpoints" \
  --threads "$(nproc)" > "$out/torch2.json"
/usr/bin/python3 bench/compare.py "$out/f32.json" "$out/bf16.json" "$out/torch1.json" \
  "$out/torch2.json"
