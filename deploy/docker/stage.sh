#!/usr/bin/env bash
# Stages the container images' contents into PREFIX: a Release build of the programs the images
# ship, then `cmake --install` of each image's component into its own folder (the rules are in
# cmake/install.cmake): PREFIX/server (the server, the client and the load generator),
# PREFIX/models (the default model) and PREFIX/sim (the simulation, the robot client and the
# scene). The Dockerfile's build stage runs this script, and its server and sim stages each copy
# their folder (the server's the model too); the CI test tests/deploy/image_test.py runs it too, and checks what it staged.
#   deploy/docker/stage.sh PREFIX [CMAKE_ARGS...]
# PREFIX must be empty or absent. Environment: BUILD_DIR (default build/), the build folder.
# It needs the packages scripts/install_deps.sh installs, and downloads nothing.
set -euo pipefail
if (($# < 1)); then
  echo "usage: deploy/docker/stage.sh PREFIX [CMAKE_ARGS...]" >&2
  exit 2
fi
prefix=$(realpath -m "$1")
shift
cd "$(dirname "$0")/../.."
build_dir=${BUILD_DIR:-build}
if [[ -e $prefix && -n $(ls -A "$prefix") ]]; then
  echo "stage.sh: $prefix is not empty" >&2
  exit 1
fi

cmake -S . -B "$build_dir" -G Ninja -DCMAKE_BUILD_TYPE=Release "$@" >/dev/null
if grep -q '^DIFFCLONE_SANITIZE:BOOL=ON' "$build_dir/CMakeCache.txt"; then
  echo "stage.sh: $build_dir is a sanitizer build; the image ships a plain Release build" >&2
  exit 1
fi
# Only the programs the images ship (target diffclone_image), not the tests and benchmarks.
cmake --build "$build_dir" --target diffclone_image -j "$(nproc)"
for component in server models sim; do
  cmake --install "$build_dir" --prefix "$prefix/$component" --component "$component" --strip \
    >/dev/null
done
echo "stage.sh: staged into $prefix:" >&2
(cd "$prefix" && find . -type f | sort | sed 's|^\./|  |' >&2)
