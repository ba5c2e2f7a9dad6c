#!/usr/bin/env bash
# The server under load, measured with diffclone_loadgen on loopback: a markdown table of
# throughput and latency against concurrency. Prints figures, asserts nothing.
#
#   bench/server_bench.sh WEIGHTS [flags for the load, e.g. --image F --steps 10 --scheduler ddim]
#   CONCURRENCY="1 4 16 64" DURATION=20s SERVER_FLAGS="--max_batch_size 16" bench/server_bench.sh ...
#   TLS=1 bench/server_bench.sh ...   the same over TLS, with a certificate made here by openssl
set -euo pipefail
cd "$(dirname "$0")/.."
weights=${1:?usage: bench/server_bench.sh WEIGHTS [loadgen flags]}
shift
concurrency=${CONCURRENCY:-1 4 16 64}
duration=${DURATION:-20s}
port=${PORT:-50151}

scratch=$(mktemp -d)
server=
trap 'if [[ -n $server ]]; then kill -TERM $server 2>/dev/null; wait $server 2>/dev/null || true; fi
      rm -rf "$scratch"' EXIT
server_tls=()
client_tls=()
if [[ ${TLS:-0} == 1 ]]; then
  openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -days 1 \
    -subj /CN=bench -addext subjectAltName=IP:127.0.0.1 \
    -keyout "$scratch/key.pem" -out "$scratch/cert.pem" 2>/dev/null
  server_tls=(--tls_cert "$scratch/cert.pem" --tls_key "$scratch/key.pem")
  client_tls=(--tls_ca "$scratch/cert.pem")
fi

# shellcheck disable=SC2086
build/server/diffclone_server --weights "$weights" --host 127.0.0.1 --port "$port" \
  --metrics_port -1 "${server_tls[@]}" ${SERVER_FLAGS:-} >&2 &
server=$!
until build/client/diffclone_client health --target "127.0.0.1:$port" "${client_tls[@]}" \
  >/dev/null 2>&1; do
  kill -0 "$server" || exit 1
  sleep 0.5
done

echo "CPU: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2), $(nproc) vCPUs" >&2
transport=plaintext
[[ ${TLS:-0} == 1 ]] && transport=TLS
echo "model: $weights; load: $*; ${duration} per row; server flags: ${SERVER_FLAGS:-(defaults)};" \
  "$transport"
echo
echo "| concurrency | calls | rps | p50 ms | p90 ms | p99 ms | mean batch | errors |"
echo "|---:|---:|---:|---:|---:|---:|---:|---:|"
for c in $concurrency; do
  out=$(mktemp)
  build/client/loadgen/diffclone_loadgen --target "127.0.0.1:$port" -c "$c" -z "$duration" \
    --skipFirst "$c" --format json --output "$out" "${client_tls[@]}" "$@"
  /usr/bin/python3 - "$c" "$out" <<'EOF'
import json, sys
c, path = sys.argv[1], sys.argv[2]
r = json.load(open(path))
p = {d["percentage"]: d["latency"] / 1e6 for d in r.get("latencyDistribution") or []}
batches = r.get("batchSizeDistribution") or {}
n = sum(batches.values())
mean_batch = sum(int(k) * v for k, v in batches.items()) / n if n else 0
errors = sum(v for k, v in r["statusCodeDistribution"].items() if k != "OK")
print(f"| {c} | {r['count']} | {r['rps']:.1f} | {p.get(50, 0):.2f} | {p.get(90, 0):.2f} | "
      f"{p.get(99, 0):.2f} | {mean_batch:.1f} | {errors} |")
EOF
  rm -f "$out"
done
