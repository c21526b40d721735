#!/usr/bin/env python3
"""Issue 14's measurements against a running release server on loopback (stdlib only).

  python3 scripts/hostile_probe.py starvation --url http://127.0.0.1:18080 [--seconds 20]
      identify latency (p50/p90/p99/max) first alone, then while 8 clients keep sending
      worst-case simulations (a feather with a 1e-9 s step cap and a 2e7-step budget);
      reports both in the same run and their ratio.

  python3 scripts/hostile_probe.py rss --url ... --pid PID
      resident memory (VmRSS of PID) before, at peak and after: 32 streams at the highest
      accepted rate (2 channels, 2 s of samples each, binary blocks), 16 concurrent 32 MB
      JSON bodies, then a 5 x 5 x 5 map build at 200 kHz over 2 s (POST /v1/maps).

Every loop is bounded in count and time and talks to loopback only.
"""
import argparse
import base64
import json
import os
import socket
import statistics
import struct
import threading
import time
import urllib.error
import urllib.request

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def post(url, body, ctype="application/json", timeout=60):
    req = urllib.request.Request(url, data=body, headers={"Content-Type": ctype})
    t0 = time.perf_counter()
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            r.read()
            code = r.status
    except urllib.error.HTTPError as e:
        e.read()
        code = e.code
    except (urllib.error.URLError, ConnectionError, TimeoutError):
        code = 0
    return code, time.perf_counter() - t0


def pct(xs, q):
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))]


def summary(name, lat, codes):
    ok = sum(1 for c in codes if c == 200)
    print(f"{name}: {len(lat)} identifications, {ok} answered 200; "
          f"p50 {1e3 * statistics.median(lat):.2f} ms, p90 {1e3 * pct(lat, 0.9):.2f} ms, "
          f"p99 {1e3 * pct(lat, 0.99):.2f} ms, max {1e3 * max(lat):.2f} ms")
    return statistics.median(lat), pct(lat, 0.99)


def identify_for(url, seconds, body):
    lat, codes = [], []
    end = time.time() + seconds
    while time.time() < end and len(lat) < 100000:
        c, dt = post(url + "/v1/identify", body)
        lat.append(dt)
        codes.append(c)
    return lat, codes


def starvation(args):
    body = open(os.path.join(ROOT, "tests/fixtures/load-trace.json"), "rb").read()
    worst = json.dumps({"impact": {"mass_kg": 1e-9, "velocity_m_s": 2.0}, "duration_s": 1.9,
                        "sample_rate_hz": 1000.0,
                        "tolerances": {"max_steps": 20000000, "max_step_s": 1e-9}}).encode()
    identify_for(args.url, 2, body)  # warm-up
    base = summary("alone", *identify_for(args.url, args.seconds, body))
    stop = time.time() + args.seconds + 2
    heavy_codes = []

    def hammer():
        while time.time() < stop:
            c, _ = post(args.url + "/v1/simulate", worst, timeout=120)
            heavy_codes.append(c)
            if c != 200:
                time.sleep(0.05)

    threads = [threading.Thread(target=hammer) for _ in range(8)]
    for t in threads:
        t.start()
    time.sleep(1)
    loaded = summary("with 8 worst-case simulations", *identify_for(args.url, args.seconds, body))
    for t in threads:
        t.join()
    kinds = {c: heavy_codes.count(c) for c in set(heavy_codes)}
    print(f"worst-case simulations: {len(heavy_codes)} answered, by status {kinds}")
    print(f"ratio loaded/alone: p50 {loaded[0] / base[0]:.2f}, p99 {loaded[1] / base[1]:.2f}")


def rss_kb(pid):
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS"):
                return int(line.split()[1])
    return 0


class Peak:
    def __init__(self, pid):
        self.pid, self.peak, self.run = pid, 0, True
        self.t = threading.Thread(target=self.watch)
        self.t.start()

    def watch(self):
        while self.run:
            self.peak = max(self.peak, rss_kb(self.pid))
            time.sleep(0.02)

    def stop(self):
        self.run = False
        self.t.join()
        return self.peak


def ws_stream(host, port, rate, seconds, out):
    s = socket.create_connection((host, port), timeout=30)
    key = base64.b64encode(os.urandom(16)).decode()
    s.sendall((f"GET /v1/stream HTTP/1.1\r\nHost: {host}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
               f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n").encode())
    head = b""
    while b"\r\n\r\n" not in head:
        head += s.recv(1)
    if b" 101 " not in head.split(b"\r\n")[0]:
        out.append("refused: " + head.split(b"\r\n")[0].decode())
        return

    def frame(op, payload):
        mask = os.urandom(4)
        n = len(payload)
        hdr = bytes([0x80 | op])
        if n < 126:
            hdr += bytes([0x80 | n])
        elif n < 65536:
            hdr += bytes([0x80 | 126]) + struct.pack(">H", n)
        else:
            hdr += bytes([0x80 | 127]) + struct.pack(">Q", n)
        return hdr + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(payload))

    s.sendall(frame(1, json.dumps({"sample_rate_hz": rate, "channels": ["force_n", "piston_acceleration_m_s2"]}).encode()))
    block = int(rate * 0.01)
    payload = struct.pack(f"<{2 * block}f", *([0.0] * (2 * block)))
    f = frame(2, payload)
    for _ in range(int(seconds / 0.01)):
        s.sendall(f)
    s.sendall(frame(8, struct.pack(">H", 1000)))
    try:
        s.recv(65536)
    except OSError:
        pass
    s.close()
    out.append("ok")


def during(pid, work):
    """Runs work(), returns (its result, peak RSS in KiB while it ran, RSS 1 s after)."""
    p = Peak(pid)
    result = work()
    peak = p.stop()
    time.sleep(1)
    return result, peak, rss_kb(pid)


def in_threads(n, fn):
    out = []
    threads = [threading.Thread(target=lambda: out.append(fn())) for _ in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return out


def rss(args):
    host, port = args.url.split("//")[1].split(":")
    port = int(port)
    pid = args.pid
    mib = lambda kb: f"{kb / 1024:.1f} MiB"
    print(f"RSS at start: {mib(rss_kb(pid))}")

    def streams():
        out = []
        in_threads(32, lambda: ws_stream(host, port, args.stream_rate, 2.0, out))
        return out

    out, peak, after = during(pid, streams)
    print(f"32 streams at {args.stream_rate:.0f} Hz x 2 channels: {out.count('ok')} ran; "
          f"RSS peak {mib(peak)}, after {mib(after)}")

    big = b'{"sample_rate_hz": 50000, "force_n": [' + b",".join([b"1.2345678"] * 3_300_000) + b"]}"
    codes, peak, after = during(pid, lambda: in_threads(16, lambda: post(args.url + "/v1/identify", big)[0]))
    print(f"16 concurrent {len(big) / 2**20:.0f} MiB JSON bodies: statuses {sorted(codes)}; "
          f"RSS peak {mib(peak)}, after {mib(after)}")

    # The map build of issue 14's table: 5 x 5 x 5 nodes at 200 kHz, 2 s (needs a server
    # without an API key, or pass it in --api-key).
    build = json.dumps({"id": "probe-%d" % os.getpid(), "source": {"source": "simulation", "settings": {
        "pressure_nodes_pa": [20000.0, 60000.0, 100000.0, 140000.0, 180000.0],
        "mass_kg": {"min": 10.0, "max": 50.0, "count": 5}, "velocity_m_s": {"min": 1.0, "max": 3.0, "count": 5},
        "sample_rate_hz": 200000.0, "duration_s": 2.0, "pretrigger_s": 0.002,
        "tolerances": {"rtol": 1e-6, "atol": 1e-6, "max_step_s": 0.001, "max_steps": 2000000}}}}).encode()
    (code, secs), peak, after = during(pid, lambda: post(args.url + "/v1/maps", build, timeout=120))
    print(f"POST /v1/maps 5x5x5 nodes at 200 kHz, 2 s: {code} in {secs:.1f} s; "
          f"RSS peak {mib(peak)}, after {mib(after)}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("what", choices=["starvation", "rss"])
    ap.add_argument("--url", default="http://127.0.0.1:18080")
    ap.add_argument("--seconds", type=float, default=20)
    ap.add_argument("--pid", type=int)
    ap.add_argument("--stream-rate", type=float, default=200000)
    a = ap.parse_args()
    starvation(a) if a.what == "starvation" else rss(a)


if __name__ == "__main__":
    main()
