"""Soak: a bounded ten-minute flight (the lemniscate repeated, ``gcs fly --laps``) through the link.

No late-tick storm of the loop's own (few late ticks overall and none bunched
in any 10 s window, beyond what the machine's stalls made late: a 100 Hz
sleeper in the test's process witnesses those), resident memory of every process grows by less than 10 % from the
end of the first lap to the end, and the tracking error per lap does not
drift.  The numbers are printed (``pytest -s``) and reported in docs/measurements.md.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np
import pytest

from tests.support import free_udp_port, processes, start_fly, start_link, start_sitl
from tests.support.witness import SleepWitness

pytestmark = [pytest.mark.process, pytest.mark.realtime]

LAPS = int(os.environ.get("SOAK_LAPS", "14"))  # 5 + 40 * 14 + 5 s = 9.5 min of mission
LAP_S = 40.0


@pytest.mark.slow
def test_soak_ten_minutes_of_laps(tmp_path: Path, machine: SleepWitness) -> None:
    vehicle_port, ground_port = free_udp_port(), free_udp_port()
    out = tmp_path / "soak"
    mission_s = 10.0 + LAP_S * LAPS
    rss: dict[str, list[tuple[float, int]]] = {"gcs": [], "sitl_vehicle": [], "link": []}
    with processes() as procs:
        sitl = start_sitl(vehicle_port)
        link = start_link(ground_port, vehicle_port, "--uplink-delay", "0.1")
        gcs = start_fly(f"udpout:127.0.0.1:{ground_port}", out, "--laps", str(LAPS))
        procs.extend([sitl, link, gcs])
        t0, _ = gcs.wait_line("motors running", 30.0)  # mission time 0 (ArduCopter profile: after the motor start)
        while gcs.alive():
            t = time.monotonic() - t0
            for p in (gcs, sitl, link):
                try:
                    rss[p.name].append((t, p.rss_kb()))
                except (OSError, RuntimeError):
                    pass
            time.sleep(2.0)
            assert t < mission_s + 120, "the soak flight overran"
        rc = gcs.wait(10.0)
        assert sitl.stop() == 0 and link.stop() == 0
    summary = json.loads((out / "summary.json").read_text())
    laps = summary["lap_rms_position_error_m"]
    data = np.genfromtxt(out / "timeseries.csv", delimiter=",", names=True)
    t = data["t"]
    late = data["lateness_ms"] > 5.0
    starts = np.arange(0.0, t[-1] - 10.0, 10.0)
    windows = [late[(t >= a) & (t < a + 10.0)].mean() for a in starts]
    # the machine's own stalls in the same windows (mission time 0 is t0 on this clock, to within the
    # start-up line's transit: a second's margin either side)
    stalled = [machine.late_fraction(t0 + a - 1.0, t0 + a + 11.0) for a in starts]
    machine_flight = machine.late_fraction(t0, t0 + t[-1])
    growth = {}
    for name, samples in rss.items():
        arr = np.array(samples, dtype=float)
        # from the end of the first lap (start-up allocations done) to the last sample in flight (before the
        # landing and the summary and figures, which load matplotlib)
        base = arr[(arr[:, 0] >= 5.0 + LAP_S) & (arr[:, 0] <= mission_s - 6.0)]
        growth[name] = (int(base[0, 1]), int(base[-1, 1]), (base[-1, 1] - base[0, 1]) / base[0, 1])
    print(f"\nsoak: {LAPS} laps, {t[-1]:.0f} s, RMS {summary['rms_position_error_m'] * 1000:.3f} mm, per lap [mm] "
          f"{[round(v * 1000, 3) for v in laps]}, late ticks {summary['late_ticks']} "
          f"(worst 10 s window {max(windows) * 100:.1f} %), skipped {summary['skipped_ticks']}, lateness "
          f"{summary['lateness_ms']}, RSS [kB] {growth}; the machine's own sleeper late in "
          f"{machine_flight * 100:.2f} % of its ticks (worst window {max(stalled) * 100:.1f} %)")
    assert rc == 0 and summary["bounded"] is True and summary["ended"] == "landed"
    # to the mission's end, or into its landing where the autopilot's land detector ended it (touchdown)
    assert t[-1] > mission_s - 1.0 or (summary.get("touchdown") is not None and t[-1] > mission_s - 5.0)
    assert len(laps) == LAPS
    # no drift: the last laps track as well as the first ones
    first, last = np.mean(laps[:3]), np.mean(laps[-3:])
    assert last < 2.0 * first + 0.0005, laps
    assert max(laps) < 3.0 * float(np.median(laps)) + 0.0005, laps
    # no late-tick storm of the loop's own: what the machine's stalls made late too (the witness, a 100 Hz
    # sleeper in this process, late in the same windows) is the VM's, not the ground station's
    assert summary["late_ticks"] < (0.01 + 2.0 * machine_flight) * len(t), (summary["late_ticks"], machine_flight)
    excess = [w - 2.0 * m for w, m in zip(windows, stalled, strict=True)]
    assert max(excess) < 0.05, [(float(a), round(w, 3), round(m, 3)) for a, w, m in zip(starts, windows, stalled,
                                                                                         strict=True) if w >= 0.05]
    # memory
    for name, (_, _, frac) in growth.items():
        assert frac < 0.10, (name, growth[name])
