# Sourced by the smoke tests: a scratch directory, and diffclone_server on a free loopback port.
#   source smoke_server.sh                 sets $work (removed at exit) and the cleanup trap
#   start_server BUILD_DIR ARGS...         starts it with ARGS, waits until it says its port,
#                                          sets $server_pid and $port
work=$(mktemp -d)
server_pid=
cleanup() {
  [[ -n $server_pid ]] && kill "$server_pid" 2>/dev/null && wait "$server_pid" 2>/dev/null
  rm -rf "$work"
}
trap cleanup EXIT

start_server() {
  local build=$1
  shift
  "$build/server/diffclone_server" "$@" --host 127.0.0.1 --port 0 --metrics_port -1 \
    > "$work/server.log" 2>&1 &
  server_pid=$!
  port=
  for _ in $(seq 1 300); do
    port=$(sed -n 's/.* on 127\.0\.0\.1:\([0-9]*\).*/\1/p' "$work/server.log")
    [[ -n $port ]] && return 0
    kill -0 "$server_pid" 2>/dev/null || { cat "$work/server.log"; exit 1; }
    sleep 0.1
  done
  echo "the server never said its port"
  cat "$work/server.log"
  exit 1
}
