#!/usr/bin/env bash
# Peak resident memory of a replica bootstrapping from a snapshot of the Ouster map, beside
# the snapshot's size and the map's own memory (server/benches/README.md, Replication).
# Needs release binaries (cargo build --release -p canopy-server -p canopy-client) and the
# pinned nats-server in target/nats-venv (.ci/run installs it).
set -euo pipefail
cd "$(dirname "$0")/../.."
bin=target/release
nats=${NATS_SERVER:-target/nats-venv/bin/nats-server}
runs=${RUNS:-3}
tmp=$(mktemp -d)
pids=()
cleanup() {
    for p in "${pids[@]}"; do kill -9 "$p" 2>/dev/null || true; wait "$p" 2>/dev/null || true; done
    rm -rf "$tmp"
}
trap cleanup EXIT

# Waits for a line matching $2 in log $1 (60 s), then prints it.
wait_for() {
    for _ in $(seq 600); do
        if line=$(grep -m1 -E "$2" "$1"); then echo "$line"; return 0; fi
        sleep 0.1
    done
    echo "no '$2' in $1:" >&2; cat "$1" >&2; return 1
}

"$bin/canopy-server" build-map --input ../shared/data/ouster_os1_128/scans.graph \
    --output "$tmp/ouster.cmap" >/dev/null
port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])')
"$nats" -js -a 127.0.0.1 -p "$port" -sd "$tmp/js" >"$tmp/nats.log" 2>&1 &
pids+=($!)
sleep 1
serve() {
    NO_COLOR=1 RUST_LOG=info "$bin/canopy-server" serve --listen 127.0.0.1:0 \
        --nats "nats://127.0.0.1:$port" --map boot --snapshot-every-frames 1 >"$1" 2>&1 &
    pids+=($!)
}
serve "$tmp/a.log"
url="http://$(wait_for "$tmp/a.log" '^listening on ' | sed 's/listening on //')"
"$bin/canopy" --server "$url" import "$tmp/ouster.cmap" >/dev/null
wait_for "$tmp/a.log" 'snapshot stored' >/dev/null
echo "snapshot: $(stat -c %s "$tmp/ouster.cmap") bytes (.cmap)"
"$bin/canopy" --server "$url" info | grep -Ei 'leaves|memory'
for i in $(seq "$runs"); do
    serve "$tmp/b$i.log"
    pid=${pids[-1]}
    wait_for "$tmp/b$i.log" 'health SERVING' >/dev/null
    grep -q 'loaded the newest snapshot' "$tmp/b$i.log" || { echo "no snapshot loaded" >&2; exit 1; }
    echo "replica $i: peak RSS $(grep VmHWM /proc/$pid/status | awk '{print $2}') kB, now $(grep VmRSS /proc/$pid/status | awk '{print $2}') kB"
    kill -9 "$pid"; wait "$pid" 2>/dev/null || true
done
