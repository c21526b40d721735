#!/usr/bin/env bash
# N concurrent real-time streams against /v1/stream (issue target: 64 streams at 50 kHz on this
# 2-core machine without falling behind real time).
#
#   bash scripts/streams.sh [STREAMS] [SECONDS]
#   ESTIMATOR=waveform bash scripts/streams.sh   # the stream's anytime estimator (default: the server's)
#
# Each stream replays a simulated trace (30 kg from 0.2 m, 150 kPa, 1% noise) at its real rate
# in 10 ms binary blocks with `impactometer replay --realtime --binary`. A stream keeps up when
# it finishes sending within a few ms of the trace's own duration, and the server's
# identification reaches the client shortly after the sample that completed the features.
set -euo pipefail
cd "$(dirname "$0")/.."
streams=${1:-64}
seconds=${2:-2}
port=${PORT:-18090}
cargo build --release --locked --quiet
bin=target/release/impactometer
work=$(mktemp -d)
$bin simulate --mass-kg 30 --drop-height-m 0.2 --pressure-pa 150000 --duration-s "$seconds" \
  --pretrigger-s 0.01 --noise 0.01 --seed 3 -o "$work/sim.json"
python3 - "$work" <<'PY'
import json, sys
d = json.load(open(sys.argv[1] + "/sim.json"))
json.dump({"sample_rate_hz": d["sample_rate_hz"], "force_n": d["contact_force_n"],
           "piston_acceleration_m_s2": d["piston_acceleration_m_s2"], "initial_gauge_pressure_pa": 150000.0},
          open(sys.argv[1] + "/trace.json", "w"))
PY
# The impact record: a fresh SQLite file (RECORD=off runs without one; RECORD=URL or PATH).
record=${RECORD:-$work/impacts.sqlite}
$bin serve --addr "127.0.0.1:$port" --record "$record" >"$work/server.log" 2>&1 &
server=$!
trap 'kill $server 2>/dev/null || true; rm -rf "$work"' EXIT
sleep 1
for i in $(seq 1 "$streams"); do
  $bin replay "$work/trace.json" ${ESTIMATOR:+--estimator "$ESTIMATOR"} --url "ws://127.0.0.1:$port/v1/stream" --realtime --binary --block-samples 500 \
    >"$work/out.$i" 2>"$work/err.$i" &
done
wait $(jobs -p | grep -v "^$server$") 2>/dev/null || true
python3 - "$work" "$streams" "$seconds" <<'PY'
import glob, re, sys
work, n, secs = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
sent, lags, ok = [], [], 0
for f in glob.glob(work + "/err.*"):
    m = re.search(r"sent \d+ samples in ([\d.]+) ms", open(f).read())
    if m:
        sent.append(float(m.group(1)) - 200.0)  # the replay waits 200 ms for late messages
for f in glob.glob(work + "/out.*"):
    for line in open(f):
        if '"type":"identification"' in line:
            ok += 1
            m = re.search(r"\(\+([\d.]+) ms after its sample\)", line)
            if m:
                lags.append(float(m.group(1)))
sent.sort(); lags.sort()
med = lambda v: v[len(v) // 2] if v else float("nan")
print(f"{n} streams of {secs:.1f} s at 50 kHz: {ok} identified; sending took median {med(sent):.1f} ms, "
      f"worst {max(sent) if sent else float('nan'):.1f} ms (real time: {1e3 * secs:.0f} ms); identification "
      f"reached the client median {med(lags):.2f} ms, worst {max(lags) if lags else float('nan'):.2f} ms after its sample")
PY
if [ "$record" != off ]; then
  sleep 1  # the writer catches up once the streams are done
  curl -fs "http://127.0.0.1:$port/metrics" | awk '/^impactometer_records_(written|dropped)_total/ {printf "%s %s  ", $1, $2} END {print ""}'
fi
