#!/usr/bin/env python3
"""Send recorded traces to an impactometer service, as a DAQ host's lab script would.

    python3 scripts/daq_client.py --url http://127.0.0.1:8080 FILE [FILE ...]
        [--pressure-pa P] [--sample-rate-hz R] [--columns force=2:kN,time=1:s]
        [--force-channel NAME] [--group NAME] [--known-velocity-m-s V] [--map-id ID]
        [--test-id ID] [--api-key KEY] [--json]

Each file goes as the lab's software wrote it, in any format the server reads, chosen by its
extension: JSON traces (.json), CSV exports (.csv, .txt, .tsv), UFF 58/58b (.uff, .unv),
NI TDMS (.tdms), MATLAB (.mat), ASAM MDF4 (.mf4, .mdf); anything else is sent as
application/octet-stream and the server tells the format from its first bytes. The options
go in the query string, the same for every format. Prints, per file, the identified mass and
velocity with their 1-sigma, the decision instant, the impact analysis's peak force and
absorbed energy, and the valve recommendation (or, with --json, the whole answer); a refused
file prints the problem's title and detail. Exits 1 if any file failed. Standard library
only.
"""
import argparse
import json
import os
import sys
import urllib.error
import urllib.parse
import urllib.request

CONTENT_TYPES = {
    ".json": "application/json",
    ".csv": "text/csv",
    ".txt": "text/csv",
    ".tsv": "text/csv",
    ".uff": "application/x-uff",
    ".unv": "application/x-uff",
    ".tdms": "application/x-tdms",
    ".mat": "application/x-matlab-data",
    ".mf4": "application/x-mdf",
    ".mdf": "application/x-mdf",
}

# Command-line option -> query parameter of POST /v1/identify.
QUERY_OPTIONS = [
    ("pressure_pa", "initial_gauge_pressure_pa"),
    ("sample_rate_hz", "sample_rate_hz"),
    ("columns", "columns"),
    ("group", "group"),
    ("force_channel", "force_channel"),
    ("acceleration_channel", "acceleration_channel"),
    ("force_units", "force_units"),
    ("known_velocity_m_s", "known_velocity_m_s"),
    ("known_velocity_sigma_m_s", "known_velocity_sigma_m_s"),
    ("known_mass_kg", "known_mass_kg"),
    ("map_id", "map_id"),
    ("decide", "decide"),
    ("test_id", "test_id"),
]


def content_type(path):
    return CONTENT_TYPES.get(os.path.splitext(path)[1].lower(), "application/octet-stream")


def identify(url, path, query, api_key=None):
    with open(path, "rb") as f:
        body = f.read()
    target = url.rstrip("/") + "/v1/identify"
    if query:
        target += "?" + urllib.parse.urlencode(query)
    headers = {"Content-Type": content_type(path)}
    if api_key:
        headers["X-Api-Key"] = api_key
    req = urllib.request.Request(target, data=body, headers=headers, method="POST")
    with urllib.request.urlopen(req, timeout=60) as resp:
        return json.load(resp)


def summary(path, r):
    u = r["uncertainty"]
    valve = r.get("valve_strategy") or {}
    line = (
        f"{path}: {r['mass_kg']:.2f} +- {u['mass_kg']:.2f} kg at {r['velocity_m_s']:.4f} +- {u['velocity_m_s']:.4f} m/s "
        f"({r['energy_j']:.1f} J), method {r['method']}, decided {1e3 * r['decision_time_s']:.1f} ms into the impact"
    )
    a = r.get("analysis")
    if a:
        line += (
            f", peak force {a['peak_force_n']['value']:.0f} N, absorbed {a['absorbed_energy_j']['value']:.1f} "
            f"+- {a['absorbed_energy_j']['sigma']:.1f} J"
        )
    k = r.get("known")
    if k:
        agrees = "agrees with" if k["consistency"]["agrees"] else "does NOT agree with"
        line += f", the trace {agrees} the stated impact"
    line += f", valve: {valve.get('strategy', 'none')} ({valve.get('note', 'no strategy map')})"
    for w in r.get("warnings", []):
        line += f"\n  warning: {w}"
    return line


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--url", default="http://127.0.0.1:8080")
    ap.add_argument("--api-key", default=os.environ.get("IMPACTOMETER_API_KEY"))
    ap.add_argument("--json", action="store_true", help="print each whole answer as JSON")
    ap.add_argument("--pressure-pa", type=float)
    ap.add_argument("--sample-rate-hz", type=float)
    ap.add_argument("--columns", help="CSV columns, e.g. force=2:kN,accel=3:g,time=1:ms")
    ap.add_argument("--group", help="TDMS group or MAT struct holding the channels")
    ap.add_argument("--force-channel")
    ap.add_argument("--acceleration-channel")
    ap.add_argument("--force-units", help="unit of UFF force records without a unit label")
    ap.add_argument("--known-velocity-m-s", type=float, help="the light gate's contact velocity")
    ap.add_argument("--known-velocity-sigma-m-s", type=float)
    ap.add_argument("--known-mass-kg", type=float)
    ap.add_argument("--map-id")
    ap.add_argument("--decide", choices=["window", "anytime"])
    ap.add_argument("--test-id")
    ap.add_argument("files", nargs="+")
    args = ap.parse_args()
    query = {q: getattr(args, a) for a, q in QUERY_OPTIONS if getattr(args, a) is not None}
    failed = 0
    for path in args.files:
        try:
            r = identify(args.url, path, query, args.api_key)
        except urllib.error.HTTPError as e:
            try:
                problem = json.load(e)
            except ValueError:
                problem = {"title": e.reason, "detail": ""}
            print(f"{path}: {e.code} {problem.get('title')}: {problem.get('detail')}")
            failed += 1
            continue
        except OSError as e:
            print(f"{path}: {e}")
            failed += 1
            continue
        print(json.dumps(r) if args.json else summary(path, r))
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
