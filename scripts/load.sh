#!/usr/bin/env bash
# Load test of POST /v1/identify on loopback (issue target: >= 5,000 req/s, p99 <= 5 ms, zero
# errors over 60 s, resident memory flat). Needs wrk (Debian: apt-get install wrk).
#
#   bash scripts/load.sh [DURATION_S] [CONNECTIONS]
#
# The trace is tests/fixtures/load-trace.json: 50 ms at 50 kHz, 2,500 samples of force and
# piston acceleration. The server is the release binary on the shipped maps; the load
# generator runs on the same machine. Before the load, a 5 s idle-loop probe measures the
# machine's own scheduling stalls (a shared VM's steal time), the baseline against which the
# tail latency must be read.
set -euo pipefail
cd "$(dirname "$0")/.."
duration=${1:-60}
conns=${2:-8}
port=${PORT:-18080}
cargo build --release --locked --quiet
python3 - <<'PY'
import time
gaps = []
t = time.perf_counter(); end = t + 5
while t < end:
    n = time.perf_counter()
    if n - t > 0.002:
        gaps.append(n - t)
    t = n
gaps.sort()
print(f"idle-loop stalls over 5 s: {len(gaps)} longer than 2 ms, longest {1e3 * (gaps[-1] if gaps else 0):.1f} ms")
PY
target/release/impactometer serve --addr "127.0.0.1:$port" --log-format json >/tmp/impactometer-load.log 2>&1 &
server=$!
trap 'kill $server 2>/dev/null || true' EXIT
sleep 1
rss() { awk '/VmRSS/ {print $2}' "/proc/$server/status"; }
# Warm up, then measure.
TRACE=tests/fixtures/load-trace.json wrk -t1 -c"$conns" -d3s -s scripts/identify.lua "http://127.0.0.1:$port/v1/identify" >/dev/null
before=$(rss)
TRACE=tests/fixtures/load-trace.json wrk -t1 -c"$conns" -d"${duration}s" --latency -s scripts/identify.lua "http://127.0.0.1:$port/v1/identify" | tee /tmp/impactometer-wrk.txt | tail -2
after=$(rss)
echo "resident memory: ${before} kB after warm-up, ${after} kB after ${duration} s"
kill -TERM $server
wait $server
echo "server exited cleanly"
