"""``gcs demo --live PORT``: the page in a real browser, headless Chromium driven by Selenium.

The browser is Debian's ``chromium`` with its ``chromium-driver`` (``/usr/bin/chromium``,
``/usr/bin/chromedriver``; ``.ci/run`` installs both); without them the test skips and says so.  The
chromedriver path is given to Selenium explicitly, so Selenium Manager never runs (it would try to
download a driver).  Chromium resolves no host name but 127.0.0.1 here (``--host-resolver-rules``): a
page that needed a CDN or any other network would fail to draw.

What the page itself counts (``window.gcsLive``, one log entry per update that received new samples
and drew them) gives the updates per second; the RMS error it shows is compared with the
``rms_position_error_m`` the ground station writes into summary.json after landing.
"""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path

import numpy as np
import pytest

from tests.support import PY, Proc, free_tcp_port, running

CHROMIUM = Path("/usr/bin/chromium")
CHROMEDRIVER = Path("/usr/bin/chromedriver")
#: Headless, and nothing of Chromium's own background traffic (its many connections are refused here).
CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--disable-dev-shm-usage", "--window-size=1200,900",
                  "--host-resolver-rules=MAP * ~NOTFOUND , EXCLUDE 127.0.0.1")
DURATION_S = 15.0
#: The page's measured-path colour (#1f77b4) as RGB.
MEASURED_RGB = (0x1F, 0x77, 0xB4)
#: Pixels of the "from above" canvas drawn in the measured-path colour (antialiased edges left out).
COUNT_MEASURED_PIXELS = """
const c=document.getElementById("top"), d=c.getContext("2d").getImageData(0,0,c.width,c.height).data;
let n=0; for(let i=0;i<d.length;i+=4){if(Math.abs(d[i]-arguments[0])<8&&Math.abs(d[i+1]-arguments[1])<8
  &&Math.abs(d[i+2]-arguments[2])<8&&d[i+3]>200)n++;} return n;
"""
#: The "from above" canvas as a PNG data URL (to see that the drawing changed).
TOP_CANVAS_IMAGE = 'return document.getElementById("top").toDataURL();'


def _chromium(profile: Path):  # noqa: ANN202 - selenium's WebDriver, imported late (it may be missing)
    """Headless Chromium under Debian's chromedriver, a fresh profile; skips when either is missing."""
    missing = [str(p) for p in (CHROMIUM, CHROMEDRIVER) if not p.is_file()]
    if missing:
        pytest.skip(f"no {' and no '.join(missing)}: the browser test needs Debian's chromium and chromium-driver "
                    "(apt-get install chromium chromium-driver; .ci/run installs them)")
    webdriver = pytest.importorskip("selenium.webdriver", reason="selenium is in the test extra: pip install '.[test]'")
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = str(CHROMIUM)
    for flag in (*CHROMIUM_FLAGS, f"--user-data-dir={profile}"):
        options.add_argument(flag)
    # an explicit driver path: Selenium Manager is skipped (no download, no network)
    service = Service(executable_path=str(CHROMEDRIVER), log_output=str(profile.parent / "chromedriver.log"))
    return webdriver.Chrome(service=service, options=options)


def _per_second(stamps_ms: list[float], start_ms: float, seconds: int) -> list[int]:
    """How many of the stamps [ms] fall in each whole second from ``start_ms`` on."""
    return [sum(start_ms + 1000 * k <= s < start_ms + 1000 * (k + 1) for s in stamps_ms) for k in range(seconds)]


@pytest.mark.process
@pytest.mark.realtime
def test_the_page_in_chromium_draws_10_updates_per_second_and_shows_the_summarys_rms(tmp_path: Path) -> None:
    driver = _chromium(tmp_path / "profile")
    try:
        port = free_tcp_port()
        out = tmp_path / "demo"
        url = f"http://127.0.0.1:{port}/"
        demo = Proc([PY, "-m", "gcs", "demo", "--live", str(port), "--duration", f"{DURATION_S:g}",
                     "--no-offline", "--quiet", "--out", str(out)], name="gcs demo")
        with running(demo):
            demo.wait_line(f"live page on {url}", 60.0)
            driver.get(url)
            assert driver.title == "gcs live"
            mid_pixels, mid_seen, mid_image = None, None, None
            end = time.monotonic() + 120.0
            while demo.alive() and time.monotonic() < end:
                time.sleep(0.5)
                live = driver.execute_script("return {updates: gcsLive.updates, polls: gcsLive.polls}")
                if mid_pixels is None and live["updates"] > 20 * DURATION_S / 2:  # (20 Hz: half the mission)
                    mid_pixels, mid_seen = driver.execute_script(COUNT_MEASURED_PIXELS, *MEASURED_RGB), live
                    mid_image = driver.execute_script(TOP_CANVAS_IMAGE)
            assert demo.wait(60.0) == 0, demo.text()
        time.sleep(0.5)  # (the page's next polls fail: the flight is over)
        live = driver.execute_script("return gcsLive")
        end_pixels = driver.execute_script(COUNT_MEASURED_PIXELS, *MEASURED_RGB)
        end_image = driver.execute_script(TOP_CANVAS_IMAGE)
        feed_text = driver.find_element("id", "feed").text
        rms_cell = driver.find_element("css selector", "#tab tr:nth-child(2) td:nth-child(4)")
        rms_text, rms_page = rms_cell.text, float(rms_cell.get_attribute("data-rms-m"))
        scored = int(rms_cell.get_attribute("data-samples"))
        vehicle = driver.find_element("css selector", "#tab tr:nth-child(2) td:nth-child(1)").text
        loaded = driver.execute_script("return performance.getEntriesByType('resource').map(e => e.name)")
        linked = driver.execute_script(
            "return [...document.querySelectorAll('[src],[href]')].map(e => e.src || e.href)")
    finally:
        driver.quit()

    summary = json.loads((out / "summary.json").read_text())
    series = np.genfromtxt(out / "timeseries.csv", delimiter=",", names=True)
    # (the loop's rate is not asserted here: on a loaded machine it drops with or without a browser; that
    # polling the page does not slow it is tests/test_live.py's test, with no browser's CPU in the way)
    assert summary["bounded"] is True and vehicle == "vehicle 1"

    # nothing but the ground station's own address was fetched; nothing links elsewhere
    assert loaded and all(name.startswith(f"{url}data?since=") for name in loaded), loaded
    assert all(link.startswith("data:") for link in linked), linked

    # >= 10 updates per second, each second of the flight, by the page's own clock
    log = live["log"]
    assert log, live
    stamps = [entry["ms"] for entry in log]
    seconds = int((stamps[-1] - stamps[0]) / 1000) - 2  # whole seconds, the first and the last one left out
    assert seconds >= DURATION_S - 4, (seconds, len(log))  # samples flow for the whole mission (and landing)
    per_second = _per_second(stamps, stamps[0] + 1000, seconds)
    assert min(per_second) >= 10, per_second
    # every update drew what the page holds: six curves of every sample received so far
    received = np.cumsum([entry["samples"] for entry in log])
    assert [entry["points"] for entry in log] == [6 * min(int(n), 6000) for n in received]
    # every tick's sample reached the page (the same rows as timeseries.csv), and the canvas shows them
    assert received[-1] == len(series)
    # the path is drawn mid-flight and at the end, and the drawing moved on in between (the pixel count itself
    # need not grow: the view rescales as the path widens, and a 1-px antialiased line is counted by colour)
    assert mid_pixels is not None and mid_pixels > 0 and end_pixels > 0, (mid_seen, mid_pixels, end_pixels)
    assert mid_image != end_image, mid_seen
    assert live["failed"] > 0 and "no data" in feed_text  # the page says the flight is over

    # the RMS error the page shows is the summary's: same window, same samples, same definition
    w0, w1 = summary["metrics_window_s"]
    assert scored == int(np.count_nonzero((series["t"] >= w0) & (series["t"] <= w1)))
    rms = summary["rms_position_error_m"]
    # The summary is computed from timeseries.csv, written with 9 significant digits ('%.9g'); the page gets
    # the full doubles.  Positions are below 10 m here, so each of the six coordinates of an error moves by
    # at most 5e-9 m, the error norm by at most sqrt(3) * 1e-8 m, and so its RMS: 5e-8 m covers that 3-fold.
    assert abs(rms_page - rms) <= 5e-8, (rms_page, rms)
    print(f"page: updates per second {per_second}, RMS {rms_page!r} m shown as {rms_text!r} mm, {scored} samples "
          f"scored; summary.json: {rms!r} m; flight {summary['achieved_rate_hz']:.2f} Hz, "
          f"load average {os.getloadavg()[0]:.1f}")
    shown = float(rms_text.split()[0]) / 1000  # four significant digits, in mm
    assert abs(shown - rms) <= 0.5 * 10 ** (math.floor(math.log10(rms)) - 3) + 5e-8, (rms_text, rms)
