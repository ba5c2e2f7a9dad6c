#!/usr/bin/env bash
# The server under load, measured with diffclone_loadgen on loopback: a markdown table of
# throughput and latency against concurrency. Prints figures, asserts nothing.
#
#   bench/server_bench.sh WEIGHTS [flags for the load, e.g. --image F --steps 10 --scheduler ddim]
#   CONCURRENCY="1 4 16 64" DURATION=20s SERVER_FLAGS="--max_batch_size 16" bench/server_bench.sh ...
#   TLS=1 bench/server_bench.sh ...   the same over TLS, with a certificate made here by openssl
# BUILD_DIR (build): the build whose programs run; PORT (50151). bench/batching_bench.sh compares
# the server's step- and request-level batching the same way.
set -euo pipefail
cd "$(dirname "$0")/.."
source bench/bench_lib.sh
weights=${1:?usage: bench/server_bench.sh WEIGHTS [loadgen flags]}
shift
concurrency=${CONCURRENCY:-1 4 16 64}
duration=${DURATION:-20s}
port=${PORT:-50151}

scratch=$(mktemp -d)
trap 'bench_stop_server; rm -rf "$scratch"' EXIT
server_tls=()
client_tls=()
if [[ ${TLS:-0} == 1 ]]; then
  openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -days 1 \
    -subj /CN=bench -addext subjectAltName=IP:127.0.0.1 \
    -keyout "$scratch/key.pem" -out "$scratch/cert.pem" 2>/dev/null
  server_tls=(--tls_cert "$scratch/cert.pem" --tls_key "$scratch/key.pem")
  client_tls=(--tls_ca "$scratch/cert.pem")
fi
bench_health_flags=("${client_tls[@]}")

# shellcheck disable=SC2086
bench_start_server "$port" --weights "$weights" "${server_tls[@]}" ${SERVER_FLAGS:-}

bench_cpu_line >&2
transport=plaintext
[[ ${TLS:-0} == 1 ]] && transport=TLS
echo "model: $weights; load: $*; ${duration} per row; server flags: ${SERVER_FLAGS:-(defaults)};" \
  "$transport"
echo
bench_table header concurrency
for c in $concurrency; do
  out=$scratch/c$c.json
  "$bench_loadgen" --target "127.0.0.1:$port" -c "$c" -z "$duration" \
    --skipFirst "$c" --format json --output "$out" "${client_tls[@]}" "$@"
  bench_table row "$out" "$c"
done
