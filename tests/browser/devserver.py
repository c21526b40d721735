#!/usr/bin/env python3
"""Development server for the impactometer web page (Python standard library only).

Serves the page with the same paths and the same Content-Security-Policy as the binary:

    /                 -> web/index.html
    /api              -> web/api.html
    /assets/<path>    -> web/<path>          (every file under web/ except README.md)
    /examples/<name>  -> tests/fixtures/<name> (the three shipped example traces)

and forwards the API (/v1/*, /openapi.json, /healthz, /readyz, /metrics) to a running
`impactometer serve`. A request with `Upgrade: websocket` (GET /v1/stream) is tunnelled as raw
TCP to the upstream server, so the page's live view works through this server too.

    /tmp/impactometer-dev serve --addr 127.0.0.1:18080 --maps maps &
    python3 tests/browser/devserver.py --port 18081 --upstream http://127.0.0.1:18080
"""

import argparse
import http.client
import http.server
import os
import posixpath
import select
import socket
import sys
import threading
import urllib.parse

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))
WEB = os.path.join(ROOT, "web")
FIXTURES = os.path.join(ROOT, "tests", "fixtures")

CSP = (
    "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data: blob:; "
    "connect-src 'self'; font-src 'self'; base-uri 'none'; form-action 'none'; "
    "frame-ancestors 'none'"
)

EXAMPLES = {
    "trace-30kg-0.2m-150kPa.json": "application/json",
    "trace-30kg-0.2m-150kPa.csv": "text/csv; charset=utf-8",
    "trace-30kg-0.2m-150kPa.uff": "application/x-uff",
}

TYPES = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".svg": "image/svg+xml",
    ".png": "image/png",
    ".json": "application/json",
    ".txt": "text/plain; charset=utf-8",
    "": "text/plain; charset=utf-8",  # LICENSE, NOTICE
}

PROXIED = ("/v1/", "/openapi.json", "/healthz", "/readyz", "/metrics")
HOP = {
    "connection", "keep-alive", "proxy-authenticate", "proxy-authorization", "te",
    "trailers", "transfer-encoding", "upgrade", "host", "content-length",
}


def content_type(path):
    return TYPES.get(os.path.splitext(path)[1].lower(), "application/octet-stream")


class Handler(http.server.BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"
    server_version = "impactometer-devserver"
    upstream = ("127.0.0.1", 18080)

    def log_message(self, fmt, *args):
        if not self.server.quiet:
            sys.stderr.write("devserver: " + (fmt % args) + "\n")

    # --- static -----------------------------------------------------------------------------

    def send_bytes(self, status, ctype, body, head=False, extra=()):
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Content-Security-Policy", CSP)
        self.send_header("X-Content-Type-Options", "nosniff")
        self.send_header("Cache-Control", "no-cache")
        for k, v in extra:
            self.send_header(k, v)
        self.end_headers()
        if not head:
            self.wfile.write(body)

    def not_found(self, head=False):
        body = (
            b'{"type":"/problems/not-found","title":"Not found","status":404,'
            b'"detail":"no such page or asset"}'
        )
        self.send_bytes(404, "application/problem+json", body, head)

    def static_file(self, path):
        """The file on disk for a request path, or None."""
        if path == "/":
            return os.path.join(WEB, "index.html"), TYPES[".html"]
        if path == "/api":
            return os.path.join(WEB, "api.html"), TYPES[".html"]
        if path.startswith("/examples/"):
            name = path[len("/examples/"):]
            if name in EXAMPLES:
                return os.path.join(FIXTURES, name), EXAMPLES[name]
            return None
        if path.startswith("/assets/"):
            rel = posixpath.normpath(path[len("/assets/"):])
            if rel.startswith("..") or rel.startswith("/") or rel in (".", "README.md"):
                return None
            if rel.endswith(".html"):
                return None
            full = os.path.join(WEB, *rel.split("/"))
            if os.path.isfile(full):
                return full, content_type(full)
        return None

    def serve_static(self, head=False):
        path = urllib.parse.urlsplit(self.path).path
        hit = self.static_file(path)
        if hit is None or not os.path.isfile(hit[0]):
            return self.not_found(head)
        with open(hit[0], "rb") as f:
            body = f.read()
        self.send_bytes(200, hit[1], body, head)

    # --- proxy ------------------------------------------------------------------------------

    def is_proxied(self):
        path = urllib.parse.urlsplit(self.path).path
        return any(path == p or (p.endswith("/") and path.startswith(p)) for p in PROXIED)

    def proxy(self):
        length = int(self.headers.get("Content-Length") or 0)
        body = self.rfile.read(length) if length else None
        conn = http.client.HTTPConnection(*self.upstream, timeout=60)
        headers = {k: v for k, v in self.headers.items() if k.lower() not in HOP}
        headers["Host"] = "%s:%d" % self.upstream
        try:
            conn.request(self.command, self.path, body=body, headers=headers)
            resp = conn.getresponse()
            data = resp.read()
        except OSError as e:
            msg = (
                '{"type":"/problems/upstream","title":"Upstream unavailable","status":502,'
                '"detail":"devserver could not reach the impactometer server: %s"}' % e
            ).replace("\\", "/")
            return self.send_bytes(502, "application/problem+json", msg.encode())
        finally:
            conn.close()
        self.send_response(resp.status, resp.reason)
        for k, v in resp.getheaders():
            if k.lower() not in HOP and k.lower() != "content-security-policy":
                self.send_header(k, v)
        self.send_header("Content-Length", str(len(data)))
        self.send_header("Content-Security-Policy", CSP)
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(data)

    def tunnel(self):
        """Raw TCP tunnel for a WebSocket upgrade: replay the request, then copy bytes."""
        try:
            up = socket.create_connection(self.upstream, timeout=10)
        except OSError as e:
            body = ("devserver could not reach the impactometer server: %s" % e).encode()
            return self.send_bytes(502, "text/plain; charset=utf-8", body)
        up.settimeout(None)
        lines = ["%s %s HTTP/1.1" % (self.command, self.path)]
        for k, v in self.headers.items():
            if k.lower() == "host":
                v = "%s:%d" % self.upstream
            lines.append("%s: %s" % (k, v))
        up.sendall(("\r\n".join(lines) + "\r\n\r\n").encode("latin-1"))
        client = self.connection
        # A WebSocket client sends nothing more until it has the 101 answer, so nothing of its
        # sits in rfile's buffer: from here on, copy between the two sockets.
        socks = [client, up]
        try:
            while True:
                ready, _, _ = select.select(socks, [], [], 120)
                if not ready:
                    break
                done = False
                for s in ready:
                    data = s.recv(65536)
                    if not data:
                        done = True
                        break
                    (up if s is client else client).sendall(data)
                if done:
                    break
        except OSError:
            pass
        finally:
            up.close()
        self.close_connection = True

    # --- methods ----------------------------------------------------------------------------

    def do_GET(self):
        if self.headers.get("Upgrade", "").lower() == "websocket" and self.is_proxied():
            return self.tunnel()
        if self.is_proxied():
            return self.proxy()
        return self.serve_static()

    def do_HEAD(self):
        if self.is_proxied():
            return self.proxy()
        return self.serve_static(head=True)

    def do_POST(self):
        if self.is_proxied():
            return self.proxy()
        self.send_bytes(405, "application/problem+json",
                        b'{"type":"/problems/method-not-allowed","title":"Method not allowed",'
                        b'"status":405,"detail":"only GET here"}', extra=[("Allow", "GET, HEAD")])

    do_PUT = do_DELETE = do_PATCH = do_POST

    def do_OPTIONS(self):
        if self.is_proxied():
            return self.proxy()
        self.send_bytes(204, "text/plain", b"", extra=[("Allow", "GET, HEAD")])


class Server(http.server.ThreadingHTTPServer):
    daemon_threads = True
    allow_reuse_address = True
    quiet = False


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=18081)
    ap.add_argument("--upstream", default="http://127.0.0.1:18080",
                    help="the impactometer server (http://host:port)")
    ap.add_argument("--quiet", action="store_true", help="no request log")
    a = ap.parse_args()
    u = urllib.parse.urlsplit(a.upstream)
    Handler.upstream = (u.hostname or "127.0.0.1", u.port or 80)
    srv = Server((a.host, a.port), Handler)
    srv.quiet = a.quiet
    print("devserver: http://%s:%d/ (API from %s)" % (a.host, srv.server_port, a.upstream),
          flush=True)
    try:
        srv.serve_forever()
    except KeyboardInterrupt:
        pass


if __name__ == "__main__":
    main()
