#!/usr/bin/env bash
# The README's test command: installs what is missing, builds, and runs every test.
#   scripts/test.sh             Release build in build/, all tests (parity fixtures included).
#   scripts/test.sh --sanitize  AddressSanitizer + UBSan build in build-asan/; reuses build/'s
#                               fixtures and skips the full-size model cases (labels `full` and
#                               `slow`: the shipped model in closed loop took 286 s there, on
#                               code the tiny model's cases run too), the Python tests (label
#                               `python`) and the proto check (label `proto`), which the Release
#                               run has done.
# ctest labels (tests/CMakeLists.txt): full, python, slow, proto, deploy; e.g. `ctest -LE slow`.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/install_deps.sh

jobs=$(nproc)
if [[ ${1:-} == --sanitize ]]; then
  # -g1: line tables, enough for the sanitizers' stack traces, at less compile and link time.
  BUILD_DIR=build-asan scripts/build.sh -DCMAKE_BUILD_TYPE=RelWithDebInfo -DDIFFCLONE_SANITIZE=ON \
    -DCMAKE_CXX_FLAGS_RELWITHDEBINFO="-O2 -g1 -DNDEBUG" -DDIFFCLONE_BUILD_BENCH=OFF \
    -DDIFFCLONE_TESTDATA_DIR="$PWD/build/testdata"
  # intercept_tls_get_addr=0: GCC 12's runtime takes a dynamic TLS block that happens to begin
  # 16 bytes into a page for a pre-2.25 glibc header and reads the words before it; when that
  # happens in a process that dlopened Mesa (the simulation's renderer), LeakSanitizer's tracer
  # segfaults at exit ("Tracer caught signal 11", a failure with no leak; fixed after GCC 13).
  export ASAN_OPTIONS=detect_leaks=1:abort_on_error=1:intercept_tls_get_addr=0
  export UBSAN_OPTIONS=print_stacktrace=1
  export LSAN_OPTIONS=suppressions=$PWD/tests/lsan.supp
  ctest --test-dir build-asan --output-on-failure -j "$jobs" -LE 'full|slow|python|proto'
else
  scripts/build.sh
  ctest --test-dir build --output-on-failure -j "$jobs"
fi
