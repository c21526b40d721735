#!/usr/bin/env python3
"""Peak memory of `impactometer identify` on a 2 GiB TDMS file of 16 channels, 2 of them read.

    python3 -m venv .ci/.venv && .ci/.venv/bin/pip install npTDMS numpy
    cargo build --release --locked
    .ci/.venv/bin/python scripts/tdms_memory_probe.py [--binary target/release/impactometer]

The file (written by npTDMS, an independent writer, into a temporary folder, deleted at the
end) is a logger's file of one drop: 32 segments, each holding a stretch of the drop's two
channels ("Force", N, and "Accel", m/s^2, float64, 50 kHz: the samples of
tests/fixtures/trace-30kg-0.2m-150kPa.json split over the segments) and, beside them in the
same segments, 14 wide channels ("Strain01".."Strain14", float64 at 1 MHz, about 146 MiB
each) that the identification does not read. The trace read is a sensible identification
input (within MAX_TRACE_SAMPLES), while the file is 2 GiB: a reader that held the file, or
touched the other channels' bytes, would show it in the peak RSS.

It runs the binary's `identify` on it (choosing the two channels by name), measures the
child's peak RSS (getrusage of the child), checks that the answer is the JSON trace's, and
asserts the peak below 200 MiB. It prints the time of each step.
"""
import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))
FIXTURE = os.path.join(ROOT, "tests", "fixtures", "trace-30kg-0.2m-150kPa.json")
SEGMENTS = 32
WIDE = 14
LIMIT_MIB = 200.0


def write(path, size_bytes, trace):
    from nptdms import ChannelObject, GroupObject, RootObject, TdmsWriter

    fs = trace["sample_rate_hz"]
    force = np.asarray(trace["force_n"], dtype=np.float64)
    accel = np.asarray(trace["piston_acceleration_m_s2"], dtype=np.float64)
    n = len(force)
    per_wide = size_bytes // (WIDE * SEGMENTS * 8)
    # One block of noise, written for every wide channel of every segment (its values do not
    # matter, its bytes do).
    block = np.random.default_rng(20260423).standard_normal(per_wide)
    cuts = np.linspace(0, n, SEGMENTS + 1).astype(int)
    props = lambda unit, dt: {"unit_string": unit, "wf_increment": dt, "wf_start_offset": 0.0}
    with TdmsWriter(path) as w:
        for s in range(SEGMENTS):
            lo, hi = cuts[s], cuts[s + 1]
            objs = [
                RootObject({"name": "drop-30kg-0.2m-wide"}),
                GroupObject("Drop", {"initial_gauge_pressure_pa": trace["initial_gauge_pressure_pa"]}),
                ChannelObject("Drop", "Force", force[lo:hi], props("N", 1.0 / fs)),
                ChannelObject("Drop", "Accel", accel[lo:hi], props("m/s^2", 1.0 / fs)),
            ]
            objs += [
                ChannelObject("Drop", "Strain%02d" % (k + 1), block, props("um/m", 1e-6))
                for k in range(WIDE)
            ]
            w.write_segment(objs)


def identify(binary, path, extra):
    cmd = [binary, "identify", path] + extra
    p = subprocess.run(cmd, capture_output=True)
    if p.returncode != 0:
        sys.exit("%s failed: %s" % (" ".join(cmd), p.stderr.decode(errors="replace")))
    return json.loads(p.stdout)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    default = os.path.join(ROOT, "target", "release", "impactometer")
    if not os.path.exists(default):
        default = os.path.join(ROOT, "target", "debug", "impactometer")
    ap.add_argument("--binary", default=default)
    ap.add_argument("--size-gib", type=float, default=2.0)
    ap.add_argument("--dir", default=None, help="folder for the temporary file (default: the system's)")
    a = ap.parse_args()
    with open(FIXTURE) as f:
        trace = json.load(f)
    with tempfile.TemporaryDirectory(dir=a.dir) as tmp:
        path = os.path.join(tmp, "wide.tdms")
        t0 = time.monotonic()
        write(path, int(a.size_gib * 2**30), trace)
        size = os.path.getsize(path)
        t1 = time.monotonic()
        print("wrote %s: %.2f GiB, %d segments, %d channels, in %.1f s"
              % (path, size / 2**30, SEGMENTS, WIDE + 2, t1 - t0))
        # The first child: getrusage(RUSAGE_CHILDREN) holds its peak alone.
        got = identify(a.binary, path, ["--force-channel", "Force", "--acceleration-channel", "Accel"])
        peak_mib = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0
        t2 = time.monotonic()
        print("identify: peak RSS %.1f MiB (limit %.0f), in %.2f s" % (peak_mib, LIMIT_MIB, t2 - t1))
    want = identify(a.binary, FIXTURE, [])
    for k in ("mass_kg", "velocity_m_s"):
        if abs(got[k] - want[k]) > 1e-9 * abs(want[k]):
            sys.exit("%s: %r from the TDMS file, %r from the JSON trace" % (k, got[k], want[k]))
    print("the answer is the JSON trace's: mass %.3f kg, velocity %.4f m/s" % (got["mass_kg"], got["velocity_m_s"]))
    if peak_mib >= LIMIT_MIB:
        sys.exit("peak RSS %.1f MiB is not below %.0f MiB" % (peak_mib, LIMIT_MIB))
    print("ok: %.1f MiB < %.0f MiB; total %.1f s" % (peak_mib, LIMIT_MIB, time.monotonic() - t0))


if __name__ == "__main__":
    main()
