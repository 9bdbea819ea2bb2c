"""``gcs fly --live``: the read-only page and its data endpoint (gcs.flight.live).

Here the data the page draws is fetched with urllib, from a feed filled in-process and from a real flight
of the three processes, and the page's own script runs in Node.js against a stub document; the page in a
real browser (headless Chromium) during ``gcs demo --live``: tests/test_live_browser.py.
"""

from __future__ import annotations

import json
import math
import re
import time
import urllib.request
from pathlib import Path

import pytest

from gcs.flight.live import SAMPLE_COLUMNS, LiveFeed, LiveServer
from tests.support import free_udp_port, running, start_fly, start_link, start_sitl


def _get(url: str) -> bytes:
    with urllib.request.urlopen(url, timeout=5) as reply:  # noqa: S310 - 127.0.0.1 only
        return reply.read()


@pytest.mark.unit
def test_feed_and_server_give_new_samples_only_and_stay_bounded() -> None:
    feed = LiveFeed(maxlen=50)
    feed.add_vehicle("vehicle 1")
    feed.add_vehicle("vehicle 2", window=lambda: (0.5, 1.0))
    server = LiveServer(feed, 0).start()
    try:
        assert server.url.startswith("http://127.0.0.1:")
        page = _get(server.url).decode()
        assert "<canvas" in page and "/data?since=" in page and "http" not in page.split("<script>")[1]
        for k in range(120):
            feed.append("vehicle 1", (k * 0.01, 0.0, 0.0, -1.0, 0.0, 0.0, -1.0, 0.0, 0.0, -1.0, 0.0, float("nan")))
        feed.set_status("vehicle 1", {"mode": "GUIDED_NOGPS", "armed": True})
        doc = json.loads(_get(server.url + "data?since=0"))
        assert doc["columns"] == list(SAMPLE_COLUMNS)
        rows = doc["vehicles"]["vehicle 1"]["samples"]
        assert len(rows) == 50 and rows[-1][0] == doc["seq"] == 120  # bounded: the newest 50
        assert rows[-1][-1] is None  # NaN travels as null (JSON has no NaN)
        assert doc["vehicles"]["vehicle 1"]["status"] == {"mode": "GUIDED_NOGPS", "armed": True}
        assert doc["vehicles"]["vehicle 1"]["total"] == 120  # appended in all: the page knows it missed 70
        assert doc["vehicles"]["vehicle 1"]["window_s"] is None
        assert doc["vehicles"]["vehicle 2"] == {"status": {}, "samples": [], "total": 0, "window_s": [0.5, 1.0]}
        middle = json.loads(_get(server.url + "data?since=100"))["vehicles"]["vehicle 1"]["samples"]
        assert [row[0] for row in middle] == list(range(101, 121))
        again = json.loads(_get(server.url + f"data?since={doc['seq']}"))
        assert again["vehicles"]["vehicle 1"]["samples"] == [] and again["seq"] == 120
        assert _get(server.url + "health") == b"ok"
    finally:
        server.stop()


@pytest.mark.unit
def test_a_busy_port_is_a_one_line_error() -> None:
    feed = LiveFeed()
    first = LiveServer(feed, 0)
    try:
        with pytest.raises(ValueError, match="cannot listen on 127.0.0.1"):
            LiveServer(feed, first.port)
    finally:
        first.httpd.server_close()


@pytest.mark.process
@pytest.mark.realtime
def test_live_page_follows_a_flight_at_10_hz(tmp_path: Path) -> None:
    sitl = start_sitl(autopilot="ardupilot")
    ground_port = free_udp_port()
    link = start_link(ground_port, sitl.port, "--uplink-delay", "0.1")
    out = tmp_path / "fly"
    with running(sitl, link):
        fly = start_fly(f"udpout:127.0.0.1:{ground_port}", out, "--duration", "12", "--live", "0")
        with running(fly):
            line = fly.wait_line(lambda ln: "live page on http://127.0.0.1:" in ln, 30.0)[1]
            url = re.search(r"http://127\.0\.0\.1:\d+/", line).group(0)
            seq, polls, samples, statuses = 0, 0, 0, []
            end = time.monotonic() + 40.0
            while fly.alive() and time.monotonic() < end:
                try:
                    doc = json.loads(_get(url + f"data?since={seq}"))
                except OSError:  # (the page closes when the flight has landed)
                    break
                vehicle = doc["vehicles"]["vehicle 1"]
                samples += len(vehicle["samples"])
                if vehicle["samples"]:
                    assert vehicle["samples"][0][0] > seq  # only new ones
                seq = doc["seq"]
                statuses.append(vehicle["status"])
                polls += 1
                time.sleep(0.1)
            assert fly.wait(60.0) == 0, fly.text()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["bounded"] is True
    assert samples >= 0.9 * summary["setpoints_sent"]  # every tick's sample reached the page
    assert any(s.get("mode") == "GUIDED_NOGPS" and s.get("armed") for s in statuses)
    assert any(s.get("rtt_ms") and 90 < s["rtt_ms"] < 130 for s in statuses)
    assert polls > 50
    assert 95.0 < summary["achieved_rate_hz"] < 105.0  # the page did not slow the loop


NODE_HARNESS = r"""
const BASE = process.argv[2];
const cells = []; let strokes = 0, polls = 0;
globalThis.window = globalThis;
const ctx = new Proxy({}, {get: (o, k) => k === "stroke" ? () => { strokes++; } : (k in o ? o[k] : () => {}),
                           set: (o, k, v) => { o[k] = v; return true; }});
function cell() { return {_t: "", dataset: {}, set textContent(v) { this._t = String(v); },
                          get textContent() { return this._t; }}; }
const table = {rows: [{}], deleteRow() { this.rows.pop(); },
               insertRow() { const r = {cells: [], insertCell() { const c = cell(); this.cells.push(c); return c; }};
                 this.rows.push(r); cells.push(r.cells); return r; }};
globalThis.document = {getElementById: id => id === "tab" ? table : {getContext: () => ctx}};
const realFetch = globalThis.fetch;
globalThis.fetch = (u, o) => realFetch(BASE + u, o);
const realSetTimeout = globalThis.setTimeout;
globalThis.setTimeout = (f, ms, ...rest) => {
  if (f.name !== "poll") return realSetTimeout(f, ms, ...rest);  // (Node's own timers)
  if (!(Number.isFinite(ms) && ms >= 0)) { console.log(JSON.stringify({badDelay: ms})); process.exit(1); }
  polls++;
  if (polls < 3) return realSetTimeout(f, 0);
  const last = table.rows.slice(1).map(r => r.cells.map(c => c.textContent));
  const rms = table.rows.slice(1).map(r => [r.cells[3].dataset.rmsM, r.cells[3].dataset.samples]);
  console.log(JSON.stringify({polls, strokes, last, rms, live: globalThis.gcsLive}));
  process.exit(0);
};
"""


@pytest.mark.unit
def test_the_pages_script_draws_and_tabulates_the_data(tmp_path: Path) -> None:
    """The page's own JavaScript, run by Node.js with a stub document against the real server."""
    import shutil
    import subprocess

    from gcs.flight.live import PAGE

    node = shutil.which("node")
    if node is None:
        pytest.skip("no node")
    feed = LiveFeed(maxlen=150)  # (200 appended: the page gets the newest 150 and says it missed 50)
    window = (0.505, 1.495)
    feed.add_vehicle("vehicle 1", window=lambda: window)
    feed.add_vehicle("vehicle 2")  # no metrics window: no RMS
    errors = [0.01 * (1 + k % 3) for k in range(200)]
    for label in ("vehicle 1", "vehicle 2"):
        for k in range(200):
            t = k * 0.01
            feed.append(label, (t, 0.1 * t, 0.0, -t / 2, 0.1 * t, 0.0, -t / 2, 0.1 * t, 0.0, -t / 2, errors[k], 4.5))
        feed.set_status(label, {"mode": "GUIDED_NOGPS", "armed": True, "rtt_ms": 101.25, "late_ticks": 0})
    script = tmp_path / "page.js"
    script.write_text(NODE_HARNESS + PAGE.split("<script>")[1].split("</script>")[0])
    server = LiveServer(feed, 0).start()
    try:
        out = subprocess.run([node, str(script), server.url.rstrip("/")], capture_output=True, text=True, timeout=30)
    finally:
        server.stop()
    assert out.returncode == 0, out.stdout + out.stderr
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["strokes"] >= 12  # six curves per vehicle, drawn
    # the RMS over the window of the samples the page holds (k = 51 .. 149 of the newest 150: 50 .. 199)
    scored = [errors[k] for k in range(50, 200) if window[0] <= k * 0.01 <= window[1]]
    rms = math.sqrt(sum(e * e for e in scored) / len(scored))
    assert len(scored) == 99
    assert float(result["rms"][0][0]) == pytest.approx(rms, rel=1e-12) and result["rms"][0][1] == "99"
    assert result["rms"][1] == ["NaN", "0"]
    assert result["last"] == [
        ["vehicle 1", "2.0", "20.0", f"{1000 * rms:#.4g} (partial: 50 samples missed)", "4.5", "GUIDED_NOGPS",
         "armed", "101.3", "-", "0"],
        ["vehicle 2", "2.0", "20.0", "-", "4.5", "GUIDED_NOGPS", "armed", "101.3", "-", "0"],
    ]
    # one update with new samples (the first poll), then none; the points drawn: six curves of 150 samples each
    assert result["live"]["updates"] == 1 and result["live"]["log"][0]["samples"] == 300
    assert result["live"]["log"][0]["points"] == 2 * 6 * 150
