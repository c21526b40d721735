#!/usr/bin/env bash
# What the impact record costs the identification under load (issue target: at most 5% at the
# README's load figure, recording on against off in the same run). The release server on the
# shipped maps, wrk with CONNECTIONS connections on loopback posting the README's load trace
# (tests/fixtures/load-trace.json), alternating record off / on ROUNDS times, DURATION_S
# seconds each, a fresh SQLite record each time; prints each round and the medians, their
# ratio, the median of the paired round ratios (each "on" round against the "off" round just
# before it: the machine's drift cancels), and what the record wrote and dropped (its queue
# full) in the "on" rounds. The README's figure: `bash scripts/record_load.sh 5 8 8`.
#
#   bash scripts/record_load.sh [DURATION_S] [CONNECTIONS] [ROUNDS]
#
# Needs wrk (Debian: apt-get install wrk).
set -euo pipefail
cd "$(dirname "$0")/.."
duration=${1:-5}
conns=${2:-8}
rounds=${3:-8}
port=${PORT:-18085}
cargo build --release --locked --quiet
work=$(mktemp -d)
trap 'kill $server 2>/dev/null || true; rm -rf "$work"' EXIT
server=
run() {
  local mode=$1 i=$2 rec
  if [ "$mode" = on ]; then rec="$work/impacts-$i.sqlite"; else rec=off; fi
  target/release/impactometer serve --addr "127.0.0.1:$port" --record "$rec" >"$work/server.log" 2>&1 &
  server=$!
  for _ in $(seq 1 100); do
    curl -fs "http://127.0.0.1:$port/readyz" >/dev/null 2>&1 && break
    sleep 0.1
  done
  TRACE=tests/fixtures/load-trace.json wrk -t1 -c"$conns" -d2s -s scripts/identify.lua "http://127.0.0.1:$port/v1/identify" >/dev/null
  local out rps
  out=$(TRACE=tests/fixtures/load-trace.json wrk -t1 -c"$conns" -d"${duration}s" --latency -s scripts/identify.lua "http://127.0.0.1:$port/v1/identify")
  rps=$(echo "$out" | awk '/^req\/s/ {gsub(",", "", $2); print $2}')
  local written=0 dropped=0
  if [ "$mode" = on ]; then
    local m
    m=$(curl -fs "http://127.0.0.1:$port/metrics")
    written=$(echo "$m" | awk '/^impactometer_records_written_total/ {print $2}')
    dropped=$(echo "$m" | awk '/^impactometer_records_dropped_total/ {print $2}')
  fi
  kill -TERM $server
  wait $server || true
  echo "$mode $rps $written $dropped"
}
results=()
for i in $(seq 1 "$rounds"); do
  for mode in off on; do
    r=$(run "$mode" "$i")
    echo "round $i: record $r" | awk '{printf "round %s record %-3s %8s req/s  written %s  dropped %s\n", $2, $4, $5, $6, $7}'
    results+=("$r")
  done
done
printf '%s\n' "${results[@]}" | python3 -c '
import sys, statistics
rows = [l.split() for l in sys.stdin if l.strip()]
off = [float(r[1]) for r in rows if r[0] == "off"]
on = [float(r[1]) for r in rows if r[0] == "on"]
w = sum(int(float(r[2])) for r in rows if r[0] == "on")
d = sum(int(float(r[3])) for r in rows if r[0] == "on")
mo, mn = statistics.median(off), statistics.median(on)
paired = statistics.median(b / a for a, b in zip(off, on))
print(f"median throughput: record off {mo:.0f} req/s, on {mn:.0f} req/s: on/off {mn / mo:.3f}")
print(f"paired rounds, median on/off: {paired:.3f} ({(1 - paired) * 100:.1f}% cost)")
print(f"record on: {w} records written, {d} dropped (queue full): {w / max(1, w + d) * 100:.1f}% kept")
'
