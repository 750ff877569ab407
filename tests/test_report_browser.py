"""report.html in a real browser: headless Chromium (Debian's) loads the page and every figure.

Driven over the DevTools protocol on a pipe (``--remote-debugging-pipe``: JSON messages on fds 3
and 4), with nothing but the standard library. The report is served on 127.0.0.1 so that the page
may read its images' pixels (same origin). Checked for each <img>: loaded, naturalWidth > 0, not
blank (many colours, ink on the page); for the pressure-profile figure of a HIL run: its profile
lines are drawn. Needs ``apt-get install chromium`` (``.ci/run`` does); skipped without it.
"""

from __future__ import annotations

import functools
import http.server
import json
import os
import shutil
import subprocess
import threading
from pathlib import Path

import pytest
from shipped_support import oilpipe

CHROMIUM = shutil.which("chromium") or ("/usr/bin/chromium" if Path("/usr/bin/chromium").exists() else None)
pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="needs Chromium: apt-get install chromium")
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--disable-extensions", "--hide-scrollbars", "--window-size=1200,900"]

SCENARIO = """
name = "report-check"
description = "20 min from steady state: a setpoint step, an oil change, a flow-meter bias and a mode change"
duration_s = 1200
cycle_s = 2.0
start_from_rest = false
setpoint = [{ t_s = 0.0, flow_m3_s = 0.55 }, { t_s = 240.0, flow_m3_s = 0.58 }]
viscosity = [{ t_s = 0.0, m2_s = 4.0e-6 }, { t_s = 600.0, m2_s = 5.5e-6 }]
events = [
  { kind = "sensor_fault", t_s = 300.0, end_s = 420.0, tag = "nps2_suction_pressure_bar", fault = "freeze" },
  { kind = "mode", t_s = 800.0, mode = "fallback" },
  { kind = "mode", t_s = 900.0, mode = "auto" },
]
[noise]
flow_sigma_m3_s = 0.003
seed = 5
"""

PAGE_CHECK = r"""
(async () => {
  const LINES = [[31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189]];
  if (document.readyState !== 'complete') await new Promise(r => addEventListener('load', r));
  const images = [];
  for (const img of Array.from(document.images)) {
    try { await img.decode(); } catch (e) {}
    const r = {src: img.getAttribute('src'), complete: img.complete, width: img.naturalWidth,
               height: img.naturalHeight, colours: 0, ink: 0, lines: 0, error: null};
    try {
      const c = document.createElement('canvas');
      c.width = img.naturalWidth; c.height = img.naturalHeight;
      const g = c.getContext('2d');
      g.drawImage(img, 0, 0);
      const d = g.getImageData(0, 0, c.width, c.height).data;
      const seen = new Set();
      let ink = 0, n = 0;
      for (let i = 0; i < d.length; i += 4) {
        const [R, G, B] = [d[i], d[i + 1], d[i + 2]];
        seen.add((R << 16) | (G << 8) | B);
        if (R < 200 || G < 200 || B < 200) ink++;
        // matplotlib's first five line colours (the profiles), not P_max's pure red nor P_min's pure blue
        for (const [cr, cg, cb] of LINES) {
          if (Math.abs(R - cr) < 25 && Math.abs(G - cg) < 25 && Math.abs(B - cb) < 25) { r.lines++; break; }
        }
        n++;
      }
      r.colours = seen.size; r.ink = n ? ink / n : 0;
    } catch (e) { r.error = String(e); }
    images.push(r);
  }
  const rows = id => document.querySelectorAll(`#${id} tr`).length;
  return JSON.stringify({title: document.title, h1: document.querySelector('h1')?.textContent,
                         images, figcaptions: document.querySelectorAll('figcaption').length,
                         metric_rows: rows('metrics'), timeline_rows: rows('timeline'),
                         units: Array.from(document.querySelectorAll('#metrics td.unit')).map(t => t.textContent)});
})()
"""


class Chromium:
    """One headless Chromium, driven over --remote-debugging-pipe."""

    def __init__(self, profile: Path):
        to_r, to_w = os.pipe()  # we write, Chromium reads on fd 3
        from_r, from_w = os.pipe()  # Chromium writes on fd 4, we read

        def fds() -> None:
            os.dup2(to_r, 3)
            os.dup2(from_w, 4)

        self.proc = subprocess.Popen([CHROMIUM, *FLAGS, "--remote-debugging-pipe", f"--user-data-dir={profile}",
                                      "about:blank"], preexec_fn=fds, close_fds=False,
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        os.close(to_r)
        os.close(from_w)
        self.w, self.r = os.fdopen(to_w, "wb", buffering=0), os.fdopen(from_r, "rb", buffering=0)
        self.buf = b""
        self.next_id = 0
        self.events: list[dict] = []

    def _read(self) -> dict:
        while b"\0" not in self.buf:
            chunk = self.r.read(1 << 16)
            if not chunk:
                raise RuntimeError("chromium closed the DevTools pipe")
            self.buf += chunk
        msg, self.buf = self.buf.split(b"\0", 1)
        return json.loads(msg)

    def call(self, method: str, params: dict | None = None, session: str | None = None) -> dict:
        self.next_id += 1
        msg = {"id": self.next_id, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = session
        self.w.write(json.dumps(msg).encode() + b"\0")
        while True:
            reply = self._read()
            if reply.get("id") == self.next_id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply["result"]
            self.events.append(reply)

    def wait_event(self, method: str, session: str) -> dict:
        for i, ev in enumerate(self.events):
            if ev.get("method") == method and ev.get("sessionId") == session:
                return self.events.pop(i)
        while True:
            ev = self._read()
            if ev.get("method") == method and ev.get("sessionId") == session:
                return ev
            self.events.append(ev)

    def open(self, url: str) -> str:
        target = self.call("Target.createTarget", {"url": "about:blank"})["targetId"]
        session = self.call("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
        self.call("Page.enable", session=session)
        self.call("Page.navigate", {"url": url}, session=session)
        self.wait_event("Page.loadEventFired", session)
        return session

    def close(self) -> None:
        try:
            self.call("Browser.close")
        except (RuntimeError, OSError):
            pass
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(10)
        self.w.close()
        self.r.close()


def _serve(directory: Path) -> tuple[http.server.ThreadingHTTPServer, str]:
    class Quiet(http.server.SimpleHTTPRequestHandler):
        def log_message(self, *args):
            pass

    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(Quiet, directory=str(directory)))
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    return srv, f"http://127.0.0.1:{srv.server_address[1]}/report.html"


def render(report_dir: Path, tmp_path: Path) -> dict:
    srv, url = _serve(report_dir)
    browser = Chromium(tmp_path / "chromium-profile")
    try:
        session = browser.open(url)
        res = browser.call("Runtime.evaluate", {"expression": PAGE_CHECK, "awaitPromise": True,
                                                "returnByValue": True}, session=session)
        shot = browser.call("Page.captureScreenshot", {"format": "png"}, session=session)
        import base64

        (report_dir / "screenshot.png").write_bytes(base64.b64decode(shot["data"]))
        return json.loads(res["result"]["value"])
    finally:
        browser.close()
        srv.shutdown()


def assert_figures(page: dict, expected: int) -> None:
    assert len(page["images"]) == expected, page["images"]
    for img in page["images"]:
        assert img["complete"] and img["width"] > 0 and img["height"] > 0, img
        assert img["error"] is None, img
        assert img["colours"] > 50 and img["ink"] > 0.01, img  # not blank: axes, text and curves
    assert page["figcaptions"] == expected


@pytest.fixture(scope="module")
def hil_report(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("hil-report")
    sc = tmp / "report-check.toml"
    sc.write_text(SCENARIO)
    out = tmp / "out"
    proc = oilpipe("hil", "--scenario", str(sc), "--lockstep", "--out", str(out), timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return out


def test_hil_report_renders_with_every_figure_and_its_story(hil_report, tmp_path):
    page = render(hil_report, tmp_path)
    assert page["title"].startswith("oilpipe HIL: report-check (Modbus TCP, lockstep)"), page["title"]
    assert_figures(page, 7)
    prof = next(i for i in page["images"] if i["src"] == "fig_profiles.png")
    assert prof["lines"] > 1000, prof  # the profile lines are drawn (the HIL record has its profiles)
    assert page["timeline_rows"] > 5  # header + the setpoint step, fault, mode changes, ...
    assert "m3" in page["units"] and "bar" in page["units"] and "cycles" in page["units"]
    html = (hil_report / "report.html").read_text()
    for text in ("Auto -&gt; Fallback", "sensor fault freeze on nps2_suction_pressure_bar", "viscosity 5.5e-06"):
        assert text in html, text


def test_study_report_renders_with_every_figure(tmp_path):
    sc = tmp_path / "report-check.toml"
    sc.write_text(SCENARIO)
    out = tmp_path / "out"
    proc = oilpipe("study", "--scenario", str(sc), "--controllers", "pid,mpc", "--out", str(out))
    assert proc.returncode == 0, proc.stderr[-3000:]
    page = render(out, tmp_path)
    assert page["title"] == "oilpipe study: report-check (offline, pid, mpc)", page["title"]
    assert_figures(page, 7)
    prof = next(i for i in page["images"] if i["src"] == "fig_profiles.png")
    assert prof["lines"] > 1000, prof
    assert page["timeline_rows"] > 5
