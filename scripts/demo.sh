#!/usr/bin/env bash
# The main job until the server lands: build, make a full-size DiffClone model (random
# weights in DiffClone's own checkpoint formats, converted by the real exporter), and run one
# camera frame with joint positions through it with diffclone_infer.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/install_deps.sh
scripts/build.sh
model_dir=build/testdata/full  # shared with the tests: made once
/usr/bin/python3 model/python/make_parity_fixtures.py --size full --out "$model_dir" \
  --photos tests/data/photos >&2
build/model/diffclone_infer --weights "$model_dir/model.bin" --image tests/data/photos/rocket.jpg \
  --joints 0.0,-0.3,0.0,-2.2,0.0,2.0,0.8 --scheduler ddim --steps 10 --seed 1 "$@"
