#!/usr/bin/env bash
# A lab's calibration, end to end, on drops simulated at a rig that is not the reference
# (bumper 25% softer and 40% more damped, piston 15% lighter), 1% noise, 3 ms pre-trigger:
#   the drop files (CSV, as a DAQ exports them), the manifest, the fitted rig and the report
#   in target/calibration-demo/, the overlay plots in docs/figures/calibration/.
# Usage: bash scripts/calibration_demo.sh [--build-maps ID]   (release build, ~1 s; with
# --build-maps the response and strategy maps are written into maps/, ~10 s more)
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release --quiet
bin=target/release/impactometer
ex=target/calibration-demo
mkdir -p "$ex" docs/figures/calibration
cat >"$ex/truth-rig.json" <<'JSON'
{"contact": {"stiffness_n_m": 525000.0, "damping_n_s_m": 280.0}, "piston_mass_kg": 1.7}
JSON
drops=""
k=0
for spec in "20 0.20 100000" "40 0.35 300000" "30 0.10 200000" "15 0.30 100000" "50 0.25 200000" "25 0.40 300000"; do
  read -r m h p <<<"$spec"
  "$bin" simulate --mass-kg "$m" --drop-height-m "$h" --pressure-pa "$p" --rig "$ex/truth-rig.json" \
    --duration-s 0.06 --pretrigger-s 0.003 --noise 0.01 --seed $((k + 1)) --format csv -o "$ex/drop-$k.csv"
  drops="$drops${drops:+,}
    {\"file\": \"drop-$k.csv\", \"mass_kg\": $m, \"drop_height_m\": $h, \"initial_gauge_pressure_pa\": $p}"
  k=$((k + 1))
done
printf '{"drops": [%s\n]}\n' "$drops" >"$ex/labelled.json"
"$bin" calibrate "$ex/labelled.json" -o "$ex/lab-rig.json" --report "$ex/report.json" \
  --plot docs/figures/calibration "$@"
