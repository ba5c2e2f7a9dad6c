# shellcheck shell=bash
# What the server benchmarks share (bench/server_bench.sh, bench/batching_bench.sh); sourced,
# from the repository root.
#
# BUILD_DIR (default build): where diffclone_server, diffclone_client and diffclone_loadgen are.
# bench_health_flags: extra diffclone_client flags for the health check (TLS).
bench_build=${BUILD_DIR:-build}
bench_server=$bench_build/server/diffclone_server
bench_client=$bench_build/client/diffclone_client
# shellcheck disable=SC2034  # Used by the scripts that source this.
bench_loadgen=$bench_build/client/loadgen/diffclone_loadgen
bench_server_pid=
bench_health_flags=()

# PORT, then diffclone_server flags: starts the server on 127.0.0.1:PORT (no metrics port, its
# log on stderr) and returns once it answers health checks; exits if the server does.
bench_start_server() {
  local port=$1
  shift
  "$bench_server" --host 127.0.0.1 --port "$port" --metrics_port -1 "$@" >&2 &
  bench_server_pid=$!
  until "$bench_client" health --target "127.0.0.1:$port" "${bench_health_flags[@]}" \
    >/dev/null 2>&1; do
    if ! kill -0 "$bench_server_pid" 2>/dev/null; then
      echo "bench: $bench_server $* exited before it was healthy" >&2
      bench_server_pid=
      exit 1
    fi
    sleep 0.5
  done
}

# Stops the server started last (SIGTERM, a graceful drain); nothing when none runs.
bench_stop_server() {
  if [[ -n $bench_server_pid ]]; then
    kill -TERM "$bench_server_pid" 2>/dev/null || true
    wait "$bench_server_pid" 2>/dev/null || true
    bench_server_pid=
  fi
}

bench_cpu_line() {
  echo "CPU: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2), $(nproc) vCPUs"
}

# The markdown table of loadgen JSON reports: bench/loadgen_table.py header|row ...
bench_table() {
  /usr/bin/python3 "$(dirname "${BASH_SOURCE[0]}")/loadgen_table.py" "$@"
}
