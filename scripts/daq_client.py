#!/usr/bin/env python3
"""Send recorded traces to an impactometer service, as a DAQ host's lab script would.

    python3 scripts/daq_client.py --url http://127.0.0.1:8080 trace.json [more.json ...]

Each file is a JSON trace (sample_rate_hz, force_n, optional piston_acceleration_m_s2,
optional initial_gauge_pressure_pa). Prints the identified mass, velocity and decision
instant; exits 1 if any request failed. Standard library only.
"""
import argparse
import json
import sys
import urllib.error
import urllib.request


def identify(url, trace):
    req = urllib.request.Request(
        url.rstrip("/") + "/v1/identify",
        data=json.dumps(trace).encode(),
        headers={"Content-Type": "application/json"},
        method="POST",
    )
    with urllib.request.urlopen(req, timeout=30) as resp:
        return json.load(resp)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--url", default="http://127.0.0.1:8080")
    ap.add_argument("traces", nargs="+")
    args = ap.parse_args()
    failed = 0
    for path in args.traces:
        with open(path) as f:
            trace = json.load(f)
        try:
            r = identify(args.url, trace)
        except urllib.error.HTTPError as e:
            problem = json.load(e)
            print(f"{path}: {e.code} {problem.get('title')}: {problem.get('detail')}")
            failed += 1
            continue
        u = r["uncertainty"]
        valve = r.get("valve_strategy") or {}
        print(
            f"{path}: {r['mass_kg']:.2f} +- {u['mass_kg']:.2f} kg at {r['velocity_m_s']:.4f} +- {u['velocity_m_s']:.4f} m/s "
            f"({r['energy_j']:.1f} J), method {r['method']}, decided {1e3 * r['decision_time_s']:.1f} ms into the impact, "
            f"valve: {valve.get('strategy', 'none')} ({valve.get('note', 'no strategy map')})"
        )
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
