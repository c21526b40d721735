#!/usr/bin/env python3
"""Browser test of the impactometer page, in headless Chromium through Playwright.

    python3 tests/browser/test_page.py --base-url http://127.0.0.1:18081 [--screenshot-dir DIR]
                                       [--figure docs/figures/page.png]

The server at --base-url is either the binary (which serves the page) or
tests/browser/devserver.py in front of it. Needs `pip install playwright` and Debian's
chromium (/usr/bin/chromium); never `playwright install`.

Prints one line per check and, last, `N passed, M failed`; exits 1 on any failure.
"""

import argparse
import json
import math
import os
import sys
import tempfile
import time
import traceback
import urllib.error
import urllib.parse
import urllib.request

from playwright.sync_api import sync_playwright

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.abspath(os.path.join(HERE, "..", ".."))
FIXTURES = os.path.join(ROOT, "tests", "fixtures")
JSON_FIXTURE = os.path.join(FIXTURES, "trace-30kg-0.2m-150kPa.json")
UFF58B_FIXTURE = os.path.join(FIXTURES, "trace-30kg-0.2m-150kPa-58b.uff")
LAB_CSV_FIXTURE = os.path.join(FIXTURES, "lab", "trace-30kg-0.2m-150kPa-lab.csv")
LAB_BINARY_FIXTURES = [
    (os.path.join(FIXTURES, "lab", "trace-30kg-0.2m-150kPa.tdms"), "application/x-tdms"),
    (os.path.join(FIXTURES, "lab", "trace-30kg-0.2m-150kPa-v7.mat"), "application/x-matlab-data"),
]

CHROMIUM_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]

# Colours the page draws with (web/charts.js COLORS).
FORCE_RGB = (0x1F, 0x6F, 0xB4)
CLOSED_RGB = (0x4F, 0x5B, 0x69)
REALTIME_RGB = (0x1E, 0x7B, 0x34)


class Failure(Exception):
    pass


def check(cond, msg):
    if not cond:
        raise Failure(msg)


# ---- talking to the API directly -----------------------------------------------------------

def post(base, path, body, ctype, query=None):
    url = base + path + ("?" + urllib.parse.urlencode(query) if query else "")
    req = urllib.request.Request(url, data=body, method="POST", headers={"Content-Type": ctype})
    try:
        with urllib.request.urlopen(req, timeout=60) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


def get(base, path):
    with urllib.request.urlopen(base + path, timeout=60) as r:
        return json.loads(r.read())


# ---- page helpers ---------------------------------------------------------------------------

COUNT_COLOR_JS = """([sel, rgb, tol]) => {
  const canvases = document.querySelectorAll(sel + ' canvas');
  let n = 0, total = 0;
  for (const c of canvases) {
    if (!c.width || !c.height) continue;
    const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
    for (let i = 0; i < d.length; i += 4) {
      if (d[i + 3] > 0) total++;
      if (d[i + 3] > 200 && Math.abs(d[i] - rgb[0]) <= tol && Math.abs(d[i + 1] - rgb[1]) <= tol
          && Math.abs(d[i + 2] - rgb[2]) <= tol) n++;
    }
  }
  return {n, total, canvases: canvases.length};
}"""


def color_pixels(page, sel, rgb, tol=40):
    return page.evaluate(COUNT_COLOR_JS, [sel, list(rgb), tol])


def wait_identified(page, timeout=60000):
    page.wait_for_function(
        "() => { const b = document.getElementById('result-body');"
        " const s = document.getElementById('identify-status');"
        " return b && !b.hidden && s && s.textContent.startsWith('Identified'); }",
        timeout=timeout)


def wait_new_identification(page, previous, timeout=60000):
    page.wait_for_function(
        "(prev) => { const b = document.getElementById('result-body');"
        " const s = document.getElementById('identify-status');"
        " return !b.hidden && s.textContent.startsWith('Identified')"
        " && Number(b.dataset.generation || 0) > prev; }",
        arg=previous, timeout=timeout)


def stamp(page):
    """The page's identification counter now, so that the next answer can be told apart."""
    return page.evaluate("Number(document.getElementById('result-body').dataset.generation || 0)")


def squash(text):
    return " ".join(text.split())


def displayed(page, name):
    return page.eval_on_selector(
        "#%s-value" % name,
        "e => ({text: e.textContent, value: e.dataset.value, decimals: e.dataset.decimals,"
        " sigma: document.getElementById(e.id.replace('-value', '-sigma')).dataset.value})")


def rounded_matches(text, value, decimals):
    """The page rounds with toFixed: equal to Python's format except on exact ties."""
    want = format(value, ".%df" % decimals)
    if text == want:
        return True
    # an exact binary tie rounds half-up in JS and half-even in Python
    step = 10 ** -decimals
    return abs(float(text) - value) <= step / 2 * (1 + 1e-12)


def compare_identification(page, expected):
    for name, key, ukey in [("mass", "mass_kg", "mass_kg"), ("velocity", "velocity_m_s", "velocity_m_s"),
                            ("height", "drop_height_m", "drop_height_m"), ("energy", "energy_j", "energy_j")]:
        d = displayed(page, name)
        check(float(d["value"]) == expected[key],
              "%s: page shows data-value %s, POST /v1/identify says %r" % (name, d["value"], expected[key]))
        check(rounded_matches(d["text"], expected[key], int(d["decimals"])),
              "%s: displayed %r is not %r rounded to %s decimals" % (name, d["text"], expected[key], d["decimals"]))
        check(float(d["sigma"]) == expected["uncertainty"][ukey],
              "%s sigma: page %s, API %r" % (name, d["sigma"], expected["uncertainty"][ukey]))


def problem_shown(page, container):
    # The page may re-render the problem between the wait and the read (a second render of the
    # same answer): read it in the same step as the wait, and retry if it was replaced.
    sel = "%s .problem" % container
    last = None
    for _ in range(20):
        page.wait_for_selector(sel, timeout=60000)
        try:
            return page.eval_on_selector(
                sel, "e => ({title: e.dataset.title, detail: e.dataset.detail, text: e.innerText})")
        except Exception as e:  # the element was replaced in between
            last = e
            time.sleep(0.1)
    raise last


# ---- the checks -----------------------------------------------------------------------------

class Suite:
    def __init__(self, args, page, console):
        self.a = args
        self.base = args.base_url.rstrip("/")
        self.page = page
        self.console = console
        self.expected = None

    def goto_main(self):
        self.page.goto(self.base + "/", wait_until="load", timeout=60000)
        self.page.wait_for_selector("body[data-ready='true']", timeout=60000)

    # 1
    def test_page_loads(self):
        p = self.page
        self.goto_main()
        p.wait_for_selector("#maps-table tbody tr[data-map-id='reference']", timeout=60000)
        p.wait_for_function("() => document.getElementById('server-status').classList.contains('ok')",
                            timeout=60000)
        check(p.title().startswith("impactometer"), "title %r" % p.title())
        maps = get(self.base, "/v1/maps")
        rows = p.eval_on_selector_all("#maps-table tbody tr", "rs => rs.map(r => r.dataset.mapId)")
        check(rows == [m["id"] for m in maps], "maps table %r, API %r" % (rows, [m["id"] for m in maps]))
        opts = p.eval_on_selector_all("#map-select option", "os => os.map(o => o.value)")
        check(all(m["id"] in opts for m in maps), "map select %r" % opts)
        links = p.eval_on_selector_all("a", "as => as.map(a => a.getAttribute('href'))")
        check("/openapi.json" in links and "/api" in links, "links %r" % links)

    # 2
    def test_upload_json_identification(self):
        p = self.page
        with open(JSON_FIXTURE, "rb") as f:
            body = f.read()
        status, self.expected = post(self.base, "/v1/identify", body, "application/json")
        check(status == 200, "POST /v1/identify: %s %r" % (status, self.expected))
        p.set_input_files("#file-input", JSON_FIXTURE)
        wait_identified(p)
        compare_identification(p, self.expected)
        text = p.inner_text("#result-panel")
        check("Warnings" in text and "Map boundary" in text, "result panel text %r" % text[:300])
        b = p.eval_on_selector("#boundary", "e => ({flags: e.dataset.flags, text: e.textContent})")
        want = " ".join(k for k, v in self.expected["boundary"].items() if v)
        check(b["flags"] == want, "boundary flags %r, API %r" % (b["flags"], want))
        check(b["text"].strip() != "", "boundary in words is empty")
        if self.expected["method"] != "peak_to_peak":
            check(p.is_visible("#fit-residual"), "residual not shown")
            fit = self.expected.get("fit") or {}
            check(p.get_attribute("#fit-verdict", "data-verdict") == fit.get("verdict"),
                  "fit verdict %r, API %r" % (p.get_attribute("#fit-verdict", "data-verdict"), fit.get("verdict")))
        # the pressure came from the file
        check(p.input_value("#pressure-input") == "150", "pressure control %r" % p.input_value("#pressure-input"))
        # the analysis panel shows the answer's figures
        shown = p.eval_on_selector_all("#analysis-table tr", "rs => rs.map(r => [r.dataset.quantity, Number(r.querySelector('.num').dataset.value)])")
        check(len(shown) >= 8, "analysis rows %r" % shown)
        for key, value in shown:
            check(value == self.expected["analysis"][key]["value"], "analysis %s %r, API %r" % (key, value, self.expected["analysis"][key]))
        # the uncertainty budget beside the estimate: the answer's terms, then its total
        rows = p.eval_on_selector_all(
            "#budget-table tbody tr",
            "rs => rs.map(r => [r.dataset.source, ...[...r.querySelectorAll('td')].map(d => Number(d.dataset.value))])")
        budget = self.expected.get("budget")
        check(budget is not None, "the answer has no budget: %r" % sorted(self.expected))
        want = [[t["source"], t["mass_kg"], t["velocity_m_s"]] for t in budget["terms"] + [budget["total"]]]
        check(rows == want, "budget rows %r, API %r" % (rows, want))
        check(rows[-1][0] == "total" and rows[-1][1] == self.expected["uncertainty"]["mass_kg"],
              "budget total %r, uncertainty %r" % (rows[-1], self.expected["uncertainty"]))
        q = math.sqrt(sum(r[1] ** 2 for r in rows[:-1]))
        check(abs(q / rows[-1][1] - 1) < 1e-9, "the terms %r do not add in quadrature to the total" % rows)
        check(p.is_visible("#budget-table"), "the budget table is not shown")

    # 3
    def test_trace_plot_drawn(self):
        p = self.page
        check(self.expected is not None, "needs the JSON upload")
        px = color_pixels(p, "#trace-plot", FORCE_RGB)
        check(px["canvases"] >= 1, "no canvas in #trace-plot")
        check(px["n"] > 300, "trace plot: only %d force-coloured pixels (%r)" % (px["n"], px))
        marks = p.eval_on_selector_all("#trace-markers li", "ls => ls.map(l => [l.dataset.marker, l.dataset.ms])")
        got = dict((k, float(v)) for k, v in marks if k)
        f = self.expected["features"]
        want = {
            "onset": f["onset_s"] * 1000,
            "window": f["window_start_s"] * 1000,
            "peak1": f["first_peak_s"] * 1000,
            "decision": (self.expected["onset_s"] + self.expected["decision_time_s"]) * 1000,
        }
        if f.get("second_peak_s") is not None:
            want["peak2"] = f["second_peak_s"] * 1000
        for k, v in want.items():
            check(k in got and math.isclose(got[k], v, rel_tol=1e-12), "marker %s: page %r, API %r" % (k, got.get(k), v))
        # zoom and pan by keyboard change the drawing
        before = color_pixels(p, "#trace-plot", FORCE_RGB)["n"]
        p.focus("#trace-plot")
        for _ in range(3):
            p.keyboard.press("+")
        p.keyboard.press("ArrowRight")
        p.wait_for_timeout(300)
        after = color_pixels(p, "#trace-plot", FORCE_RGB)["n"]
        check(after != before, "keyboard zoom did not change the trace plot (%d pixels both)" % before)
        p.click("#trace-reset")

    # 4
    def test_map_plot_drawn(self):
        p = self.page
        p.wait_for_selector("#map-plot svg .estimate-dot", timeout=60000)
        m = get(self.base, "/v1/maps/" + self.expected["map_id"])
        nodes = p.eval_on_selector_all("#map-plot svg circle.node", "cs => cs.length")
        check(nodes >= m["mass_kg"]["nodes"] * m["velocity_m_s"]["nodes"],
              "map plot: %d nodes drawn for %dx%d" % (nodes, m["mass_kg"]["nodes"], m["velocity_m_s"]["nodes"]))
        dot = p.eval_on_selector("#map-plot svg .estimate-dot",
                                 "e => [Number(e.dataset.mass), Number(e.dataset.velocity)]")
        check(dot == [self.expected["mass_kg"], self.expected["velocity_m_s"]], "estimate dot at %r" % dot)
        ell = p.eval_on_selector_all("#map-plot svg ellipse", "es => es.map(e => [e.getAttribute('class'), Number(e.getAttribute('rx')), Number(e.getAttribute('ry'))])")
        classes = [e[0] for e in ell]
        check("ellipse-1" in classes and "ellipse-2" in classes, "ellipses %r" % ell)
        check(all(e[1] > 0 and e[2] > 0 for e in ell), "degenerate ellipse %r" % ell)
        check("1σ" in p.inner_text("#map-panel"), "no 1-sigma label")
        box = p.eval_on_selector("#map-plot svg", "s => s.getBoundingClientRect().height")
        check(box > 150, "map svg height %r" % box)

    # 5
    def test_strategy_histories(self):
        p = self.page
        p.wait_for_selector("#strategy-plot[data-series='3'] canvas", timeout=90000)
        rows = p.eval_on_selector_all("#strategy-table tbody tr", "rs => rs.map(r => r.dataset.strategy)")
        check(rows == ["closed", "constant_opening", "real_time"], "strategy rows %r" % rows)
        legend = p.eval_on_selector_all("#strategy-plot .u-legend .u-series", "ls => ls.map(l => l.innerText)")
        names = " ".join(legend)
        for n in ("closed", "constant opening", "real-time control"):
            check(n in names, "strategy legend lacks %r: %r" % (n, legend))
        e = self.expected
        status, s = post(self.base, "/v1/strategy", json.dumps({
            "mass_kg": e["mass_kg"], "velocity_m_s": e["velocity_m_s"],
            "initial_gauge_pressure_pa": e["initial_gauge_pressure_pa"], "simulate": True}).encode(),
            "application/json")
        check(status == 200, "POST /v1/strategy: %s %r" % (status, s))
        rec = s["recommendation"]
        shown = p.eval_on_selector("#strategy-summary", "e => e.dataset.strategy")
        check(shown == rec["strategy"], "recommended %r, API %r" % (shown, rec["strategy"]))
        for key in ("closed", "constant_opening", "real_time"):
            v = p.eval_on_selector("#strategy-table tr[data-strategy='%s'] td" % key, "td => Number(td.dataset.value)")
            check(math.isclose(v, rec[key]["peak_force_n"], rel_tol=1e-9),
                  "%s peak: page %r, API %r" % (key, v, rec[key]["peak_force_n"]))
        n = int(p.get_attribute("#strategy-plot", "data-points"))
        h = s["histories"]
        check(n == max(len(h[k]) for k in ("closed_contact_force_n", "constant_opening_contact_force_n",
                                            "real_time_contact_force_n")), "strategy plot points %d" % n)
        closed = color_pixels(p, "#strategy-plot", CLOSED_RGB, 20)["n"]
        blue = color_pixels(p, "#strategy-plot", FORCE_RGB, 20)["n"]
        green = color_pixels(p, "#strategy-plot", REALTIME_RGB, 20)["n"]
        check(closed > 100 and green > 100, "strategy curves: closed %d, constant %d, real-time %d pixels" % (closed, blue, green))
        if rec["note"]:
            check(rec["note"] in p.inner_text("#strategy-panel"), "note not shown")

    # 6
    def test_live_replay(self):
        p = self.page
        for fmt in ("binary", "json"):
            p.select_option("#live-format", fmt)
            p.wait_for_selector("#live-start:not([disabled])", timeout=30000)
            p.click("#live-start")
            p.wait_for_selector("#live-log li[data-type='ready']", timeout=30000)
            p.wait_for_selector("#live-log li[data-type='identification']", timeout=60000)
            li = p.eval_on_selector("#live-log li[data-type='identification']",
                                    "l => ({m: Number(l.dataset.mass), v: Number(l.dataset.velocity), text: l.innerText})")
            check(math.isclose(li["m"], self.expected["mass_kg"], rel_tol=0.02),
                  "%s stream mass %r vs batch %r" % (fmt, li["m"], self.expected["mass_kg"]))
            check(math.isclose(li["v"], self.expected["velocity_m_s"], rel_tol=0.005),
                  "%s stream velocity %r vs batch %r" % (fmt, li["v"], self.expected["velocity_m_s"]))
            p.wait_for_selector("#live-log li[data-type='closed']", timeout=60000)
            closed = p.eval_on_selector("#live-log li[data-type='closed']",
                                        "l => ({code: l.dataset.code, clean: l.dataset.clean, by: l.dataset.initiator})")
            check(closed["clean"] == "true" and closed["by"] == "client",
                  "%s stream did not end cleanly: %r" % (fmt, closed))
            px = color_pixels(p, "#live-plot", FORCE_RGB)
            check(px["n"] > 200, "live plot: %d force pixels" % px["n"])
            check(p.inner_text("#live-problem").strip() == "", "live problem shown: %r" % p.inner_text("#live-problem"))
        p.select_option("#live-format", "binary")

    # 7
    def test_live_close_reason(self):
        p = self.page
        p.evaluate("""() => { const s = document.getElementById('map-select');
            const o = document.createElement('option'); o.value = 'no-such-map'; o.textContent = 'no-such-map';
            s.appendChild(o); s.value = 'no-such-map'; }""")
        try:
            p.click("#live-start")
            prob = problem_shown(p, "#live-problem")
            check("1007" in prob["title"], "close title %r" % prob["title"])
            check("no-such-map" in prob["detail"] or prob["detail"] != "the server gave no reason",
                  "close reason %r" % prob["detail"])
            code = p.get_attribute("#live-log li[data-type='closed']", "data-code")
            check(code == "1007", "closed with %r" % code)
        finally:
            p.evaluate("""() => { const s = document.getElementById('map-select');
                s.querySelector("option[value='no-such-map']").remove(); s.value = 'reference'; }""")

    def _invalid(self, name, data, ctype):
        p = self.page
        path = os.path.join(self.a.tmp, name)
        with open(path, "wb") as f:
            f.write(data)
        status, prob = post(self.base, "/v1/identify", data, ctype)
        check(status >= 400 and "title" in prob, "POST said %s %r" % (status, prob))
        # The page asks the server to read the file (POST /v1/read), then to identify it.
        self.console.expect_http_errors += 2
        p.set_input_files("#file-input", path)
        shown = problem_shown(p, "#input-problem")
        check(shown["title"] == prob["title"], "title %r, API %r" % (shown["title"], prob["title"]))
        check(shown["detail"] == prob["detail"], "detail %r, API %r" % (shown["detail"], prob["detail"]))
        text = squash(p.inner_text("#input-problem"))
        check(squash(prob["title"]) in text and squash(prob["detail"]) in text, "problem text %r" % text)
        check(p.is_hidden("#result-body"), "stale results still shown")
        check(squash(prob["title"]) in squash(p.inner_text("#result-panel")), "result panel does not show the problem")

    # 8
    def test_invalid_csv_problem(self):
        self._invalid("no-force.csv", b"time_s,pressure_pa\n0,1\n0.00002,2\n0.00004,3\n", "text/csv")

    # 9
    def test_invalid_uff_problem(self):
        data = bytes((i * 7919 + 13) % 251 for i in range(4096))
        self._invalid("random.uff", data, "application/x-uff")

    # 10
    def test_uff_58b_upload(self):
        p = self.page
        with open(UFF58B_FIXTURE, "rb") as f:
            body = f.read()
        status, want = post(self.base, "/v1/identify", body, "application/x-uff",
                            {"initial_gauge_pressure_pa": "150000"})
        check(status == 200, "POST 58b: %s %r" % (status, want))
        p.fill("#pressure-input", "150")
        p.set_input_files("#file-input", UFF58B_FIXTURE)
        wait_identified(p)
        compare_identification(p, want)
        check("58b" in p.inner_text("#file-info"), "file info %r" % p.inner_text("#file-info"))
        px = color_pixels(p, "#trace-plot", FORCE_RGB)
        check(px["n"] > 300, "58b trace plot: %d pixels" % px["n"])

    # 10a
    def test_lab_files_read_by_the_server(self):
        """A lab's CSV (preamble, `;`, decimal commas, units in the header: ms, N, g) and its
        binary files (TDMS, MAT v7) through the file input: the page draws the samples
        the server read (POST /v1/read) and shows the identification of POST /v1/identify."""
        p = self.page
        for path, ctype in [(LAB_CSV_FIXTURE, "text/csv")] + LAB_BINARY_FIXTURES:
            with open(path, "rb") as f:
                body = f.read()
            status, read = post(self.base, "/v1/read", body, ctype)
            check(status == 200, "POST /v1/read %s: %s %r" % (path, status, read))
            status, want = post(self.base, "/v1/identify", body, ctype)
            check(status == 200, "POST /v1/identify %s: %s %r" % (path, status, want))
            gen = stamp(p)
            p.fill("#pressure-input", "")
            p.set_input_files("#file-input", path)
            wait_new_identification(p, gen)
            compare_identification(p, want)
            info = squash(p.inner_text("#file-info"))
            n = "{:,}".format(len(read["force_n"]))
            check(("%s at" % n) in info, "%s: file info %r, the server read %s samples" % (path, info, n))
            for c in read["channels"]:
                check(c["unit"] in info, "%s: channel %r not listed in %r" % (path, c, info))
            if read.get("initial_gauge_pressure_pa") is not None:
                check(p.input_value("#pressure-input") == "%g" % (read["initial_gauge_pressure_pa"] / 1000),
                      "%s: pressure from the file %r" % (path, p.input_value("#pressure-input")))
            px = color_pixels(p, "#trace-plot", FORCE_RGB)
            check(px["n"] > 300, "%s: trace plot %d pixels" % (path, px["n"]))
            if path == LAB_CSV_FIXTURE:
                check("g" in [c["unit"] for c in read["channels"]], "the lab CSV's acceleration in g: %r" % read["channels"])
                if self.a.screenshot_dir:
                    os.makedirs(self.a.screenshot_dir, exist_ok=True)
                    p.screenshot(path=os.path.join(self.a.screenshot_dir, "lab-csv.png"), full_page=True)
            else:
                if self.a.screenshot_dir:
                    p.screenshot(path=os.path.join(self.a.screenshot_dir, "lab-%s.png" % os.path.basename(path)), full_page=True)

    # 10b
    def test_drop_file(self):
        p = self.page
        with open(JSON_FIXTURE, encoding="utf-8") as f:
            text = f.read()
        gen = stamp(p)
        p.evaluate("""(text) => {
          const dt = new DataTransfer();
          dt.items.add(new File([text], 'dropped.json', {type: 'application/json'}));
          const zone = document.getElementById('drop-zone');
          for (const type of ['dragenter', 'dragover', 'drop']) {
            zone.dispatchEvent(new DragEvent(type, {dataTransfer: dt, bubbles: true, cancelable: true}));
          }
        }""", text)
        wait_new_identification(p, gen)
        compare_identification(p, self.expected)
        check("dropped.json" in p.inner_text("#file-info"), "file info %r" % p.inner_text("#file-info"))

    # 11
    def test_shipped_examples(self):
        p = self.page
        for name, ctype in (("trace-30kg-0.2m-150kPa.csv", "text/csv"),
                            ("trace-30kg-0.2m-150kPa.uff", "application/x-uff")):
            with urllib.request.urlopen(self.base + "/examples/" + name, timeout=60) as r:
                body = r.read()
            with open(os.path.join(FIXTURES, name), "rb") as f:
                check(body == f.read(), "/examples/%s differs from the fixture" % name)
            status, want = post(self.base, "/v1/identify", body, ctype, {"initial_gauge_pressure_pa": "150000"})
            check(status == 200, "POST %s: %s" % (name, status))
            token = stamp(p)
            p.select_option("#example-select", name)
            p.click("#example-load")
            wait_new_identification(p, token)
            compare_identification(p, want)
            check(p.input_value("#pressure-input") == "150", "%s: pressure %r" % (name, p.input_value("#pressure-input")))
        # back to the JSON example for the screenshots
        token = stamp(p)
        p.select_option("#example-select", "trace-30kg-0.2m-150kPa.json")
        p.click("#example-load")
        wait_new_identification(p, token)
        compare_identification(p, self.expected)

    # 11c
    def test_live_unknown_message_listed(self):
        """A message type the page does not know (one a later server may send) is listed, not fatal.

        Runs in a page of its own: the WebSocket route cannot be removed afterwards."""
        future = {"type": "a_future_message", "sample_index": 42, "mass_kg": 30.0, "note": "from the test"}

        def handler(ws):
            server = ws.connect_to_server()

            def from_server(msg):
                ws.send(msg)
                if isinstance(msg, str) and '"type":"ready"' in msg.replace(" ", ""):
                    ws.send(json.dumps(future))
            server.on_message(from_server)

        p = self.page.context.new_page()
        p.on("console", self.console.on_console)
        p.on("pageerror", self.console.on_page_error)
        try:
            p.route_web_socket("**/v1/stream", handler)
            p.goto(self.base + "/", wait_until="load", timeout=60000)
            p.wait_for_selector("body[data-ready='true']", timeout=60000)
            p.set_input_files("#file-input", JSON_FIXTURE)
            wait_identified(p)
            p.click("#live-start")
            p.wait_for_selector("#live-log li[data-type='a_future_message']", timeout=60000)
            p.wait_for_selector("#live-log li[data-type='identification']", timeout=60000)
            p.wait_for_selector("#live-log li[data-type='closed']", timeout=60000)
            text = p.inner_text("#live-log li[data-type='a_future_message']")
            check("from the test" in text, "unknown message not shown in full: %r" % text)
            # The anytime estimates before the decision are listed as such.
            check(p.query_selector("#live-log li[data-type='estimate']") is not None, "no estimate listed")
            check(p.inner_text("#live-problem").strip() == "", "problem shown: %r" % p.inner_text("#live-problem"))
            csp = p.evaluate("window.__cspViolations || []")
            check(not csp, "CSP violations: %r" % csp)
        finally:
            p.close()

    # 12
    def test_controls_labelled_and_keyboard(self):
        p = self.page
        unlabelled = p.evaluate("""() => {
          const out = [];
          for (const e of document.querySelectorAll('input, select, button, textarea')) {
            const id = e.id;
            const byFor = id && document.querySelector('label[for="' + id + '"]');
            const named = byFor || e.closest('label') || e.getAttribute('aria-label')
              || e.getAttribute('aria-labelledby') || (e.tagName === 'BUTTON' && e.textContent.trim());
            if (!named) out.push(e.outerHTML.slice(0, 80));
          }
          return out;
        }""")
        check(unlabelled == [], "controls without a label: %r" % unlabelled)
        # the file chooser, the example and the identify button are reachable with Tab
        p.focus("#example-select")
        p.keyboard.press("Tab")
        check(p.evaluate("document.activeElement.id") == "example-load", "Tab after the example select: %r" % p.evaluate("document.activeElement.id"))
        p.focus("#file-input")
        ring = p.evaluate("getComputedStyle(document.querySelector('#drop-zone .button')).outlineStyle")
        check(ring != "none", "no visible focus on the file chooser (%r)" % ring)
        # uPlot sets element.style from script (the policy allows it); the pages have none inline
        for path in ("/", "/api"):
            with urllib.request.urlopen(self.base + path, timeout=60) as r:
                html = r.read().decode()
                csp = r.headers.get("Content-Security-Policy", "")
            check("style=" not in html and "<style" not in html and "<script>" not in html,
                  "inline style or script in %s" % path)
            check("script-src 'self'" in csp and "unsafe" not in csp, "%s policy %r" % (path, csp))

    # 13
    def test_layout_widths(self):
        p = self.page
        # a finished replay in the live view, and no focus ring, for the screenshots
        p.click("#live-start")
        p.wait_for_selector("#live-log li[data-type='closed']", timeout=60000)
        p.evaluate("document.activeElement && document.activeElement.blur()")
        for w, h in ((1280, 800), (768, 1024)):
            p.set_viewport_size({"width": w, "height": h})
            p.wait_for_timeout(500)
            sw = p.evaluate("document.documentElement.scrollWidth")
            check(sw <= w, "at %dx%d the page is %d px wide (horizontal scroll)" % (w, h, sw))
            px = color_pixels(p, "#trace-plot", FORCE_RGB)
            check(px["n"] > 300, "trace plot not drawn at %dx%d" % (w, h))
            if self.a.screenshot_dir:
                os.makedirs(self.a.screenshot_dir, exist_ok=True)
                p.evaluate("window.scrollTo(0, 0)")
                p.screenshot(path=os.path.join(self.a.screenshot_dir, "page-%dx%d.png" % (w, h)))
                p.screenshot(path=os.path.join(self.a.screenshot_dir, "page-%dx%d-full.png" % (w, h)),
                             full_page=True)
            if self.a.figure and w == 1280:
                os.makedirs(os.path.dirname(os.path.abspath(self.a.figure)), exist_ok=True)
                p.screenshot(path=self.a.figure, full_page=True)
        p.set_viewport_size({"width": 1280, "height": 800})

    # 14
    def test_api_page(self):
        p = self.page
        doc = get(self.base, "/openapi.json")
        p.goto(self.base + "/api", wait_until="load", timeout=60000)
        p.wait_for_selector(".swagger-ui .opblock, .fallback .op", timeout=90000)
        text = p.inner_text("body")
        check(doc["info"]["title"] in text, "API page lacks the title %r" % doc["info"]["title"])
        for path in ("/v1/identify", "/v1/strategy", "/v1/maps"):
            check(path in text, "API page lacks %s" % path)
        ops = p.eval_on_selector_all(".swagger-ui .opblock, .fallback .op", "os => os.length")
        n_ops = sum(len(v) for v in doc["paths"].values())
        check(ops == n_ops, "API page shows %d operations, the document has %d" % (ops, n_ops))
        if self.a.screenshot_dir:
            p.screenshot(path=os.path.join(self.a.screenshot_dir, "api-1280x800.png"))
        if p.query_selector(".swagger-ui .opblock"):
            # expand an operation and run it from the page (connect-src 'self' only)
            p.click("#operations-maps-list_maps .opblock-summary-control")
            p.wait_for_selector("#operations-maps-list_maps .try-out__btn", timeout=60000)
            p.click("#operations-maps-list_maps .try-out__btn")
            p.click("#operations-maps-list_maps .execute")
            p.wait_for_selector("#operations-maps-list_maps .live-responses-table tr.response .response-col_status",
                                timeout=60000)
            st = p.inner_text("#operations-maps-list_maps .live-responses-table tr.response .response-col_status")
            check("200" in st, "Try it out on GET /v1/maps: %r" % st)
            p.click("#operations-identification-identify .opblock-summary-control")
            p.wait_for_selector("#operations-identification-identify .opblock-body", timeout=60000)
            p.wait_for_timeout(500)

    # 14b
    def test_api_page_fallback(self):
        """Without the Swagger UI bundle, api.js's own renderer lists the operations."""
        doc = get(self.base, "/openapi.json")
        page = self.page.context.new_page()
        try:
            page.route("**/swagger-ui-bundle.js", lambda route: route.fulfill(
                status=200, content_type="text/javascript", body="/* missing */"))
            page.goto(self.base + "/api", wait_until="load", timeout=60000)
            page.wait_for_selector(".fallback .op", timeout=60000)
            ops = page.eval_on_selector_all(".fallback .op", "os => os.length")
            n_ops = sum(len(v) for v in doc["paths"].values())
            check(ops == n_ops, "fallback shows %d operations of %d" % (ops, n_ops))
        finally:
            page.close()

    # 14b: the impact record
    def test_record_lists_recent_impacts_and_opens_one(self):
        p = self.page
        self.goto_main()
        p.wait_for_function("() => ['on', 'off'].includes(document.getElementById('impacts-status').dataset.record)",
                            timeout=60000)
        check(p.get_attribute("#impacts-status", "data-record") == "on",
              "the server under test keeps a record: %r" % p.inner_text("#impacts-status"))
        before = get(self.base, "/v1/impacts?limit=1000")["impacts"]
        # An identification made on the page appears at the top of the list, kept as the page's.
        prev = stamp(p)
        p.select_option("#example-select", "trace-30kg-0.2m-150kPa.json")
        p.click("#example-load")
        wait_new_identification(p, prev)
        p.wait_for_function("(n) => document.querySelectorAll('#impacts-table tbody tr').length >= Math.min(10, n)",
                            arg=len(before) + 1, timeout=60000)
        # The record is written behind the answer (the writer's queue): wait for it to land.
        deadline = time.monotonic() + 30
        after = get(self.base, "/v1/impacts?limit=1000")["impacts"]
        while len(after) <= len(before) and time.monotonic() < deadline:
            time.sleep(0.1)
            after = get(self.base, "/v1/impacts?limit=1000")["impacts"]
        check(len(after) == len(before) + 1, "one record more: %d then %d" % (len(before), len(after)))
        newest = after[0]
        p.wait_for_selector("#impacts-table tbody tr[data-impact-id='%d']" % newest["id"], timeout=60000)
        rows = p.eval_on_selector_all("#impacts-table tbody tr", "rs => rs.map(r => Number(r.dataset.impactId))")
        check(rows == [r["id"] for r in after[:len(rows)]], "list %r, API %r" % (rows, [r["id"] for r in after[:10]]))
        detail = get(self.base, "/v1/impacts/%d" % newest["id"])
        check(detail["client"] == "impactometer-page", "kept as the page's: %r" % detail["client"])
        check(detail["result"]["mass_kg"] == newest["mass_kg"], "summary and result agree")
        # Open an older one: it is identified again as when it was recorded, and not recorded twice.
        older = next((r for r in after[1:] if r["trace_stored"]), None)
        check(older is not None, "an older record with its trace: %r" % after[:3])
        expected = get(self.base, "/v1/impacts/%d" % older["id"])["result"]
        prev = stamp(p)
        p.click("#impacts-table tbody tr[data-impact-id='%d'] button" % older["id"])
        wait_new_identification(p, prev)
        compare_identification(p, expected)
        name = p.inner_text("#file-info")
        check("impact-%d" % older["id"] in name, "the file shown is the impact: %r" % name[:200])
        p.wait_for_timeout(300)
        again = get(self.base, "/v1/impacts?limit=1000")["impacts"]
        check(len(again) == len(after), "opening an impact does not record it again: %d then %d" % (len(after), len(again)))
        px = color_pixels(p, "#trace-plot", FORCE_RGB)
        check(px["n"] > 300, "the opened trace is drawn: %r" % px)
        # Its report: the link opens the printable page, which prints to a PDF holding the figures.
        href = p.get_attribute("#impacts-table tbody tr[data-impact-id='%d'] a.report-link" % older["id"], "href")
        check(href == "/v1/impacts/%d/report" % older["id"], "report link %r" % href)
        report = p.context.new_page()
        errors = []
        report.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
        report.goto(self.base + href)
        check("Impact report" in report.inner_text("body"), "the report page")
        check(report.locator("svg").count() >= 3, "the report's figures")
        pdf = report.pdf(format="A4")
        check(pdf[:5] == b"%PDF-" and len(pdf) > 10000, "the report prints to a PDF (%d bytes)" % len(pdf))
        # The PDF's text (pypdf, an independent reader) holds the recorded answer's peak force
        # and absorbed energy as the report writes quantities (value ± sigma, two digits of sigma).
        # A lab client's identification (analysis on, as by default), and its report's PDF.
        fixture = os.path.join(os.path.dirname(__file__), "..", "fixtures", "trace-30kg-0.2m-150kPa.json")
        with open(fixture, "rb") as fh:
            status, answer = post(self.base, "/v1/identify", fh.read(), "application/json")
        check(status == 200 and "analysis" in answer, "a lab client's identification: %d" % status)
        analysis = answer["analysis"]
        newest_id = get(self.base, "/v1/impacts?limit=1")["impacts"][0]["id"]
        report.goto(self.base + "/v1/impacts/%d/report" % newest_id)
        pdf = report.pdf(format="A4")
        import io
        import pypdf
        reader = pypdf.PdfReader(io.BytesIO(pdf))
        # Whitespace as one space: a table cell may wrap in print.
        text = " ".join(" ".join(pg.extract_text() or "" for pg in reader.pages).split())
        check(len(reader.pages) >= 1, "the PDF has pages: %d" % len(reader.pages))
        body_text = report.inner_text("body")
        for key in ("peak_force_n", "absorbed_energy_j"):
            q = format_quantity(analysis[key]["value"], analysis[key]["sigma"])
            check(q in body_text, "the report shows the API's %s %r" % (key, q))
            check(q in text, "the PDF's text holds %s %r (pages %d): %r" % (key, q, len(reader.pages), text[:800]))
        check(not errors, "report console errors: %r" % errors)
        report.close()

    # 15 (last: covers everything above)
    def test_console_clean(self):
        c = self.console
        csp = self.page.evaluate("window.__cspViolations || []")
        self.goto_main()  # the listener is per document: also check a fresh load
        self.page.wait_for_timeout(500)
        csp += self.page.evaluate("window.__cspViolations || []")
        check(not c.csp and not csp, "CSP violations: %r %r" % (c.csp, csp))
        check(not c.page_errors, "page errors: %r" % c.page_errors)
        unexpected = [e for e in c.errors if not c.allowed(e)]
        check(not unexpected, "console errors: %r" % unexpected)
        check(len(c.http_errors) <= c.expect_http_errors,
              "%d failed requests logged, %d expected: %r" % (len(c.http_errors), c.expect_http_errors, c.http_errors))


def format_quantity(value, sigma):
    """The report's value ± sigma (src/analysis/report.rs format_quantity, scale 1)."""
    import math
    if not math.isfinite(value):
        return "n/a"
    if not (math.isfinite(sigma) and sigma > 0):
        decimals = min(max(3 - math.floor(math.log10(abs(value))), 0), 9) if value else 0
        return "%.*f" % (decimals, value)
    decimals = min(max(1 - math.floor(math.log10(sigma)), 0), 9)
    return "%.*f ± %.*f" % (decimals, value, decimals, sigma)


class Console:
    def __init__(self):
        self.errors = []
        self.csp = []
        self.page_errors = []
        self.http_errors = []
        self.expect_http_errors = 0

    def on_console(self, msg):
        text = msg.text
        loc = msg.location or {}
        if "Content Security Policy" in text or "Content-Security-Policy" in text or "Refused to" in text:
            self.csp.append(text)
        if msg.type == "error":
            entry = {"text": text, "url": loc.get("url", "")}
            if text.startswith("Failed to load resource") and (
                    "/v1/identify" in entry["url"] or "/v1/read" in entry["url"]):
                self.http_errors.append(entry)
            else:
                self.errors.append(entry)

    def allowed(self, e):
        return False

    def on_page_error(self, err):
        self.page_errors.append(str(err))


INIT_SCRIPT = """
window.__cspViolations = [];
document.addEventListener('securitypolicyviolation', (e) => {
  window.__cspViolations.push(e.violatedDirective + ' ' + e.blockedURI + ' ' + (e.sourceFile || '') + ':' + e.lineNumber);
});
"""


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--base-url", required=True)
    ap.add_argument("--screenshot-dir")
    ap.add_argument("--figure", help="also save the 1280-wide full-page screenshot here")
    ap.add_argument("--chromium", default="/usr/bin/chromium")
    ap.add_argument("--only", help="comma-separated test names (the first ones are prerequisites)")
    a = ap.parse_args()
    a.tmp = tempfile.mkdtemp(prefix="impactometer-browser-")

    names = [n for n in Suite.__dict__ if n.startswith("test_")]
    if a.only:
        keep = set(a.only.split(","))
        names = [n for n in names if n in keep or n.replace("test_", "") in keep]
    passed = failed = 0
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=a.chromium, args=CHROMIUM_ARGS, headless=True)
        ctx = browser.new_context(viewport={"width": 1280, "height": 800}, device_scale_factor=1)
        ctx.set_default_timeout(60000)
        ctx.add_init_script(INIT_SCRIPT)
        page = ctx.new_page()
        console = Console()
        page.on("console", console.on_console)
        page.on("pageerror", console.on_page_error)
        suite = Suite(a, page, console)
        for n in names:
            t0 = time.time()
            try:
                getattr(suite, n)()
                passed += 1
                print("ok     %-40s %6.1f s" % (n, time.time() - t0), flush=True)
            except Exception as e:  # noqa: BLE001 - report every failure and go on
                failed += 1
                print("FAILED %-40s %6.1f s: %s" % (n, time.time() - t0, e), flush=True)
                if not isinstance(e, Failure):
                    traceback.print_exc()
                if a.screenshot_dir:
                    os.makedirs(a.screenshot_dir, exist_ok=True)
                    try:
                        page.screenshot(path=os.path.join(a.screenshot_dir, "failed-%s.png" % n), full_page=True)
                    except Exception:  # noqa: BLE001
                        pass
        browser.close()
    print("%d passed, %d failed" % (passed, failed))
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
