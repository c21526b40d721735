#!/usr/bin/env python3
"""The inbox folder's throughput, measured against a server this script starts on loopback
(stdlib only; every wait bounded).

  python3 scripts/inbox_probe.py --bin target/release/impactometer [--files 100]
      [--rate 20] [--settle-s 1.0]

1. `--files` copies of the shipped fixtures (JSON, CSV, UFF 58 and 58b, the lab's CSV, TDMS,
   MAT v5 and v7) dropped at `--rate` per second: the time from the first drop to the last
   file in done/, and the lag of the last one after its drop.
2. The same number dropped at once (a burst): files per second once they have settled
   (the time from the first file ready, drop + settle, to the last in done/).
Both check that every file is in done/ with its answer, none in failed/, and that the record
holds one impact per file.
"""
import argparse
import os
import shutil
import socket
import sqlite3
import subprocess
import tempfile
import time
import urllib.request

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FIXTURES = [
    ("json", "tests/fixtures/trace-30kg-0.2m-150kPa.json"),
    ("csv", "tests/fixtures/trace-30kg-0.2m-150kPa.csv"),
    ("uff", "tests/fixtures/trace-30kg-0.2m-150kPa.uff"),
    ("unv", "tests/fixtures/trace-30kg-0.2m-150kPa-58b.uff"),
    ("csv", "tests/fixtures/lab/trace-30kg-0.2m-150kPa-lab.csv"),
    ("tdms", "tests/fixtures/lab/trace-30kg-0.2m-150kPa.tdms"),
    ("mat", "tests/fixtures/lab/trace-30kg-0.2m-150kPa-v5.mat"),
    ("mat", "tests/fixtures/lab/trace-30kg-0.2m-150kPa-v7.mat"),
]


def free_port():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


def wait_ready(port):
    for _ in range(400):
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/readyz", timeout=1) as r:
                if r.status == 200:
                    return
        except OSError:
            pass
        time.sleep(0.05)
    raise SystemExit("the server did not come up")


def run(args, label, rate):
    work = tempfile.mkdtemp(prefix="inbox-probe-")
    inbox = os.path.join(work, "inbox")
    os.makedirs(inbox)
    db = os.path.join(work, "impacts.sqlite")
    port = free_port()
    log = open(os.path.join(work, "serve.log"), "w")
    srv = subprocess.Popen(
        [args.bin, "serve", "--addr", f"127.0.0.1:{port}", "--maps", os.path.join(ROOT, "maps"),
         "--record", db, "--inbox", inbox, "--inbox-poll-s", "0.05",
         "--inbox-settle-s", str(args.settle_s), "--maps-watch-s", "0"],
        stdout=log, stderr=log)
    try:
        wait_ready(port)
        blobs = [(ext, open(os.path.join(ROOT, p), "rb").read()) for ext, p in FIXTURES]
        t0 = time.monotonic()
        for k in range(args.files):
            ext, b = blobs[k % len(blobs)]
            tmp = os.path.join(inbox, f".drop-{k:04}.{ext}.part")
            with open(tmp, "wb") as f:
                f.write(b)
            os.rename(tmp, os.path.join(inbox, f"drop-{k:04}.{ext}"))
            if rate:
                time.sleep(1.0 / rate)
        last_drop = time.monotonic()
        done = os.path.join(inbox, "done")
        deadline = time.monotonic() + 600
        while time.monotonic() < deadline:
            if len(os.listdir(done)) >= 2 * args.files:
                break
            time.sleep(0.01)
        end = time.monotonic()
        failed = os.listdir(os.path.join(inbox, "failed"))
    finally:
        srv.terminate()
        srv.wait(30)
    n = sqlite3.connect(db).execute("SELECT COUNT(*) FROM impacts WHERE door = 'inbox'").fetchone()[0]
    ok = len(os.listdir(done)) == 2 * args.files and not failed and n == args.files
    if rate:
        print(f"{label}: {args.files} files at {rate}/s: dropped in {last_drop - t0:.2f} s, "
              f"all done {end - t0:.2f} s after the first drop (the last {end - last_drop:.2f} s "
              f"after its drop; settle {args.settle_s} s); recorded {n}; failed {len(failed)}; "
              f"{'OK' if ok else 'NOT OK'}")
    else:
        busy = max(end - (last_drop + args.settle_s), 1e-9)
        print(f"{label}: {args.files} files at once: all done {end - t0:.2f} s after the first "
              f"drop, {args.files / busy:.0f} files/s once settled; recorded {n}; failed "
              f"{len(failed)}; {'OK' if ok else 'NOT OK'}")
    shutil.rmtree(work, ignore_errors=True)
    return ok


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--bin", default=os.path.join(ROOT, "target/release/impactometer"))
    ap.add_argument("--files", type=int, default=100)
    ap.add_argument("--rate", type=float, default=20.0)
    ap.add_argument("--settle-s", type=float, default=1.0)
    args = ap.parse_args()
    ok = run(args, "paced", args.rate)
    ok = run(args, "burst", 0.0) and ok
    raise SystemExit(0 if ok else 1)


if __name__ == "__main__":
    main()
