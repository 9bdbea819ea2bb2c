"""Many vehicles from one ground-station process: one fixed-rate loop, one :class:`MissionFlight` each.

Every vehicle has its own connection (its own link), its own controller (eqs. 7 and 15) and its own copy
of the mission, centred where it stands (so vehicles placed apart fly shifted copies).  Preparation
(pre-flight checks, mode, arming) and the wind-down (landing, disarming) run in one thread per vehicle,
because they wait for answers; the mission loop itself is single-threaded: each tick polls every
connection, then computes and sends each vehicle's setpoint for the moment it is computed.

Output: ``out/vehicle-K/`` holds what ``gcs fly`` writes for one vehicle (summary.json, timeseries.csv,
flight.tlog); ``out/summary.json`` the fleet's figures (per vehicle and overall), ``out/fleet.png`` the
traces.
"""

from __future__ import annotations

import math
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np

import link.rtmode as rtmode
from gcs.flight.live import start_live
from gcs.flight.mavlink_client import ConnectionFailed, mavlink, readable_clients
from gcs.flight.mission import (
    FLIGHT_COLUMNS,
    FlightAborted,
    FlightConfig,
    MissionFlight,
    _StopRequest,
    frozen_heap,
)
from gcs.report.results import write_json


def fleet_configs(base: FlightConfig, connects: list[str], out: Path) -> list[FlightConfig]:
    """One FlightConfig per connection: ``out/vehicle-K``, a ``vehicle K:`` label, K = 1..N, unused streams off."""
    return [
        replace(base, connect=url, out=Path(out) / f"vehicle-{k}", label=f"vehicle {k}: ", stop_unused_streams=True)
        for k, url in enumerate(connects, start=1)
    ]


class SlotClock:
    """The fleet's schedule: vehicle k of N is due at ``t0 + (n + k / N) / rate`` (tick n).

    The N computations are spread evenly over each period instead of run back to back, so a vehicle's
    setpoint waits only for its own computation, and the load on the loop is even.  On the monotonic clock;
    nothing drifts: a late slot is computed late (and counted by its vehicle), a slot a whole period late is
    skipped by the caller.
    """

    def __init__(self, rate_hz: float, vehicles: int, t0: float) -> None:
        self.period = 1.0 / rate_hz
        self.vehicles = vehicles
        self.t0 = t0
        self.slot = 0

    @property
    def vehicle(self) -> int:
        """Index of the vehicle whose slot is next."""
        return self.slot % self.vehicles

    @property
    def tick(self) -> int:
        """Tick number of the next slot."""
        return self.slot // self.vehicles

    def due(self) -> float:
        """Monotonic time of the next slot [s]."""
        return self.t0 + self.slot * self.period / self.vehicles

    def wait(self, clients: list) -> float:
        """Read telemetry from the clients until the next slot is due; the time it is then.

        Only the clients that select() reports readable are read (polling all N at every slot cost more
        than the computations themselves at N = 10).
        """
        due = self.due()
        while True:
            left = due - time.monotonic()
            for client in readable_clients(clients, left):
                client.poll()
            if left <= 0:
                return time.monotonic()

    def advance(self) -> None:
        """On to the next slot."""
        self.slot += 1


def _prepare_all(flights: list[MissionFlight]) -> list[str]:
    """Prepare every vehicle at once; the ready ones stream idle setpoints until all are. Returns the errors."""
    go = threading.Event()
    settled = [threading.Event() for _ in flights]

    def prepare(index: int, flight: MissionFlight) -> str | None:
        try:
            flight.prepare()
        except (FlightAborted, ConnectionFailed, OSError) as exc:
            return f"{flight.label}{exc}"
        finally:
            settled[index].set()
        period = 1.0 / flight.config.rate_hz
        while not go.wait(period):  # armed on the ground: keep its setpoint stream (and failsafe) fed
            flight.hover_idle()
            flight.client.poll()
        return None

    with ThreadPoolExecutor(max_workers=len(flights)) as pool:
        futures = [pool.submit(prepare, k, f) for k, f in enumerate(flights)]
        for event in settled:
            event.wait()
        go.set()
        return [r for r in (f.result() for f in futures) if r is not None]


def _disarm_quietly(flight: MissionFlight) -> None:
    """A fleet that does not start: disarm what this run armed (on the ground), ignore the answer."""
    if flight.armed_by_us:
        try:
            flight.client.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (0.0,))
        except (ConnectionFailed, OSError):
            pass


def run_fleet(configs: list[FlightConfig], out: Path) -> dict:
    """Fly every vehicle's mission from one loop; return the fleet summary (also ``out/summary.json``).

    Parameters
    ----------
    configs : list of FlightConfig
        One per vehicle (:func:`fleet_configs`); ``rate_hz`` and ``quiet`` of the first apply to the loop.
    out : Path
        Fleet directory.

    Raises
    ------
    FlightAborted
        A vehicle failed its pre-flight checks or refused to arm: nothing took off, the others were disarmed.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    lead = configs[0]
    flights = [MissionFlight(c) for c in configs]
    stop: _StopRequest | None = None
    skipped = [0] * len(flights)
    cpu0 = None
    live = None
    try:
        live = start_live(flights, lead.live_port)
        errors = _prepare_all(flights)
        if errors:
            with ThreadPoolExecutor(max_workers=len(flights)) as pool:
                list(pool.map(_disarm_quietly, flights))
            raise FlightAborted("; ".join(errors) + f" ({len(errors)} of {len(flights)} vehicles; none took off)")
        with frozen_heap():
            t0 = time.monotonic()
            cpu0 = (t0, time.process_time())
            for flight in flights:
                flight.begin(t0)
            slots = SlotClock(lead.rate_hz, len(flights), t0)
            last_tick = [int(round(f.duration * lead.rate_hz)) for f in flights]
            stop = _StopRequest()
            active = set(range(len(flights)))
            clients = [f.client for f in flights]  # of the active vehicles (rebuilt when one ends)
            next_report = 1.0
            while active:
                k, tick = slots.vehicle, slots.tick
                if k not in active:
                    slots.advance()
                    continue
                flight = flights[k]
                if tick >= last_tick[k]:
                    active.discard(k)
                    clients = [flights[j].client for j in sorted(active)]
                    continue
                scheduled = slots.due()
                now = slots.wait(clients)
                if stop.requested is not None:
                    for j in active:
                        flights[j].stop(stop.requested, now - t0)
                    break
                if now - scheduled > slots.period:  # this vehicle's whole period has gone by: skip its tick
                    skipped[k] += 1
                elif not flight.tick(now, scheduled):
                    active.discard(k)
                    clients = [flights[j].client for j in sorted(active)]
                if not lead.quiet and k == 0 and now - t0 >= next_report:
                    next_report += 1.0
                    sys.stderr.write(f"\rgcs: fleet t={now - t0:5.1f} s  flying {len(active)}/{len(flights)}  "
                                     f"late ticks {sum(f.late_ticks for f in flights)}  skipped {sum(skipped)}   ")
                    sys.stderr.flush()
                slots.advance()
        if not lead.quiet:
            sys.stderr.write("\n")
        with ThreadPoolExecutor(max_workers=len(flights)) as pool:
            list(pool.map(MissionFlight.wind_down, flights))
    finally:
        if live is not None:
            live.stop()
        if stop is not None:
            stop.restore()
        for flight in flights:
            flight.close()
        rtmode.leave()  # --realtime: the results are no real-time work
    summaries = [flight.results(n, cpu0, figures=False) for flight, n in zip(flights, skipped)]
    return _fleet_summary(flights, summaries, out)


def _fleet_summary(flights: list[MissionFlight], summaries: list[dict], out: Path) -> dict:
    """The fleet's summary.json: per vehicle and overall (bounded, on time, CPU)."""
    lateness = np.concatenate([f.series[:, FLIGHT_COLUMNS.index("lateness_ms")] for f in flights] or [np.zeros(1)])
    if lateness.size == 0:
        lateness = np.zeros(1)
    vehicles = [
        {
            "vehicle": k,
            "connect": s["connect"],
            "sysid": f.client.target_system,
            "bounded": s.get("bounded"),
            "failure": s.get("failure"),
            "rms_position_error_m": s.get("rms_position_error_m"),
            "max_position_error_m": s.get("max_position_error_m"),
            "max_tilt_deg": s.get("max_tilt_deg"),
            "achieved_rate_hz": s.get("achieved_rate_hz"),
            "late_ticks": s.get("late_ticks"),
            "lateness_ms": s.get("lateness_ms"),
            "measured_rtt_s": s.get("measured_rtt_s"),
            "origin": list(f.mission.origin),
            "dir": str(f.out.relative_to(out)) if f.out.is_relative_to(out) else str(f.out),
        }
        for k, (f, s) in enumerate(zip(flights, summaries), start=1)
    ]
    rms = [v["rms_position_error_m"] for v in vehicles if v["rms_position_error_m"] is not None]
    summary = {
        "vehicles": len(flights),
        "rate_hz": flights[0].config.rate_hz,
        "scheme": flights[0].config.controller.scheme,
        "tau_s": flights[0].config.controller.tau,
        "all_bounded": all(bool(v["bounded"]) for v in vehicles),
        "late_ticks": sum(v["late_ticks"] or 0 for v in vehicles),  # setpoints computed > half a period late
        "skipped_ticks": sum(s.get("skipped_ticks") or 0 for s in summaries),  # a whole period late: not sent
        "lateness_ms": {  # over every vehicle's setpoints: computed time - its scheduled slot
            "p50": float(np.percentile(lateness, 50)),
            "p99": float(np.percentile(lateness, 99)),
            "max": float(lateness.max()),
        },
        "loop_cpu_percent": summaries[0].get("loop_cpu_percent"),
        "worst_rms_position_error_m": max(rms) if rms else None,
        "per_vehicle": vehicles,
    }
    summary["every_tick_on_time"] = summary["skipped_ticks"] == 0 and summary["late_ticks"] == 0
    try:
        summary["files"] = ["summary.json", *_fleet_figure(flights, out)]
    except Exception as exc:  # noqa: BLE001 - a figure must not lose the numbers
        summary["figure_error"] = str(exc)
    write_json(out / "summary.json", summary)
    return summary


def _fleet_figure(flights: list[MissionFlight], out: Path) -> list[str]:
    """fleet.png: every vehicle's north-east trace against its desired path, and its error norm."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    col = {n: i for i, n in enumerate(FLIGHT_COLUMNS)}
    fig, (trace, error) = plt.subplots(1, 2, figsize=(12, 5))
    for k, flight in enumerate(flights, start=1):
        series = flight.series
        if len(series) == 0:
            continue
        line, = trace.plot(series[:, col["y"]], series[:, col["x"]], lw=1.0, label=f"vehicle {k}")
        trace.plot(series[:, col["y_d"]], series[:, col["x_d"]], ":", lw=0.8, color=line.get_color())
        flown = series[:, [col["x"], col["y"], col["z"]]]
        err = np.linalg.norm(flown - series[:, [col["x_d"], col["y_d"], col["z_d"]]], axis=1)
        error.semilogy(series[:, col["t"]], np.maximum(err, 1e-6), lw=0.8, color=line.get_color())
    trace.set_xlabel("east y [m]")
    trace.set_ylabel("north x [m]")
    trace.set_aspect("equal", adjustable="datalim")
    trace.set_title("flown (solid) and desired (dotted)")
    if len(flights) <= 12:
        trace.legend(fontsize=7)
    error.set_xlabel("t [s]")
    error.set_ylabel("|position error| [m]")
    error.set_title(f"{len(flights)} vehicles, one ground station")
    fig.tight_layout()
    fig.savefig(out / "fleet.png", dpi=110)
    plt.close(fig)
    return ["fleet.png"]


def fleet_line(summary: dict, out: Path) -> str:
    """The one-line result of a fleet flight."""
    worst = summary.get("worst_rms_position_error_m")
    worst_text = "n/a" if worst is None or not math.isfinite(worst) else f"{worst * 100:.2f} cm"
    bounded = sum(1 for v in summary["per_vehicle"] if v["bounded"])
    lat = summary["lateness_ms"]
    return (
        f"fleet of {summary['vehicles']}: {bounded} bounded, worst RMS position error {worst_text}, "
        f"late ticks {summary['late_ticks']}, skipped {summary['skipped_ticks']}, "
        f"lateness p99 {lat['p99']:.2f} ms max {lat['max']:.2f} ms, CPU {summary['loop_cpu_percent'] or 0:.1f}% "
        f"-> {out}/"
    )
