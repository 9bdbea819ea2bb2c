"""``gcs identify FILE.tlog``: the vehicle's attitude response, thrust map and telemetry age from a flight log.

Reads SET_ATTITUDE_TARGET (as sent), ATTITUDE, ATTITUDE_TARGET and LOCAL_POSITION_NED
(:mod:`gcs.report.tlog`), cuts the flight into its blocks (``--schedule``), fits the models of
:mod:`gcs.control.identification` (first order + delay, second order + delay, and ArduPilot's
square-root input shaping with its attitude loop, :mod:`sitl_vehicle.response`), prints a table and
writes ``identify.json`` (docs/identification.md).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from gcs.config import ConfigError, positive_float


def add_parser(sub) -> None:
    """Register ``identify`` on the ``gcs`` subparsers."""
    p = sub.add_parser("identify", help="fit the vehicle's attitude response, thrust map and telemetry age "
                       "from a tlog (table and identify.json)")
    p.add_argument("tlog", metavar="FILE.tlog", help="the flight's telemetry log (or an npz written by "
                   "--export-npz, which holds its schedule)")
    p.add_argument("--schedule", metavar="FILE.json", default=None,
                   help="the flight's blocks ({\"schedule\": [{\"label\", \"t_unix\"}, ...]}); without it the "
                   "whole flight is one block per axis")
    p.add_argument("--out", metavar="DIR", default="runs/identify", help="output directory (default runs/identify)")
    p.add_argument("--config-out", metavar="FILE.toml", default=None,
                   help="also write a [controller] table with the fitted first-order attitude lag")
    p.add_argument("--models", default="first-order,second-order,ardupilot",
                   help="comma-separated models to fit: first-order, second-order, ardupilot (square-root "
                   "shaping with the rate feed-forward), sqrt-no-ff (without it, as PX4), cascade (a P loop around a "
                   "delayed rate loop, as PX4) "
                   "(default first-order,second-order,ardupilot)")
    p.add_argument("--export-npz", metavar="FILE.npz", default=None,
                   help="also write the identification's columns over the schedule's span, compact "
                   "(float32, a few hundred kB: what tests/data holds)")
    p.add_argument("--max-evals", type=positive_float, default=600,
                   help="simulations per fit (Nelder-Mead budget, default 600)")


def _shaping_model(rate_feedforward: bool = True):
    """The square-root shaping model of :mod:`sitl_vehicle.response` as a fit target.

    With ``rate_feedforward`` False the setpoints' body rates are ignored (PX4) and the search
    starts from :data:`sitl_vehicle.response.PX4_GUESS`, else from ArduCopter's defaults.
    """
    from gcs.control.identification import ResponseModel
    from sitl_vehicle.response import ARDUCOPTER_DEFAULTS, PX4_GUESS, ResponseParams, simulate_axis

    def simulate(params, t_cmd, cmd, ff, t_out, delay_s):
        return simulate_axis(ResponseParams(*params, 0.0, rate_feedforward), t_cmd, cmd, ff, t_out, delay_s)

    start = ARDUCOPTER_DEFAULTS if rate_feedforward else PX4_GUESS
    name = "ardupilot sqrt shaping" if rate_feedforward else "sqrt shaping, no rate feed-forward"
    return ResponseModel(name, ("input_tc_s", "accel_max_rad_s2", "angle_p", "rate_tc_s"), tuple(start[:4]), simulate)


def _cascade_model():
    """PX4's attitude as a P loop around a delayed rate loop (:func:`sitl_vehicle.response.cascade_axis`) as a
    fit target: P [1/s] and the rate loop's delay d [s]; the fitted delay is the setpoints' way to the P loop."""
    from gcs.control.identification import ResponseModel
    from sitl_vehicle.response import cascade_axis

    def simulate(params, t_cmd, cmd, ff, t_out, delay_s):
        return cascade_axis(params[0], params[1], t_cmd, cmd, t_out, delay_s)

    return ResponseModel("cascade (P loop around a delayed rate loop)", ("p_per_s", "rate_delay_s"), (5.0, 0.08),
                         simulate)


def _whole_flight(setpoints: dict) -> list[tuple[str, float]]:
    t = setpoints["t"]
    return [("roll_all", float(t[0])), ("pitch_all", float(t[0])), ("end", float(t[-1]))]


def run_identify(args: argparse.Namespace) -> dict:
    """Fit everything, print the table, write the files; returns the JSON document."""
    from gcs.control.identification import (
        FIRST_ORDER,
        SECOND_ORDER,
        attitude_blocks,
        fit_model,
        fit_thrust_map,
        telemetry_age,
    )
    from gcs.report.tlog import read_schedule, read_tlog

    path = Path(args.tlog)
    if not path.is_file():
        raise ConfigError(f"no such tlog: {path}")
    compact_schedule = None
    if path.suffix == ".npz":  # a flight already cut down by --export-npz (tests/data)
        from gcs.report.tlog import read_compact

        log, compact_schedule = read_compact(path)
    else:
        log = read_tlog(path)
    if not log.setpoints or not log.attitude:
        raise ConfigError(f"{path}: needs SET_ATTITUDE_TARGET (sent) and ATTITUDE")
    if compact_schedule is not None and args.schedule:
        raise ConfigError(f"{path}: an npz holds its own schedule (times relative to it); drop --schedule")
    if compact_schedule is not None:
        schedule = compact_schedule
        blocks = attitude_blocks(schedule, log.setpoints, log.attitude)
    elif args.schedule:
        try:
            schedule = read_schedule(args.schedule)
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise ConfigError(f"{args.schedule}: not a schedule ({type(exc).__name__}: {exc})") from None
        if args.export_npz:
            from gcs.report.tlog import write_compact

            write_compact(log, schedule, args.export_npz)
            print(f"wrote {args.export_npz}")
        # "roll_all"/"pitch_all" need both axes over one window; a schedule gives each block its own
        if not any(label.startswith(("roll", "pitch")) for label, _ in schedule):
            raise ConfigError(f"{args.schedule}: no roll or pitch block")
        blocks = attitude_blocks(schedule, log.setpoints, log.attitude)
    else:
        schedule = _whole_flight(log.setpoints)
        t0, t1 = schedule[0][1], schedule[-1][1]
        blocks = attitude_blocks([("roll_all", t0), ("end", t1)], log.setpoints, log.attitude) + \
            attitude_blocks([("pitch_all", t0), ("end", t1)], log.setpoints, log.attitude)
    if not blocks:
        raise ConfigError("no roll or pitch block with setpoints and ATTITUDE in it")
    models = {"first-order": FIRST_ORDER, "second-order": SECOND_ORDER}
    wanted = [m.strip() for m in args.models.split(",") if m.strip()]
    unknown = set(wanted) - set(models) - {"ardupilot", "sqrt-no-ff", "cascade"}
    if unknown:
        raise ConfigError(f"unknown models {sorted(unknown)} (known: first-order, second-order, ardupilot, "
                          "sqrt-no-ff, cascade)")
    fits = {}
    for name in wanted:
        model = (_shaping_model(name != "sqrt-no-ff") if name in ("ardupilot", "sqrt-no-ff")
                 else _cascade_model() if name == "cascade" else models[name])
        print(f"fitting {model.name} on {len(blocks)} blocks ...", file=sys.stderr, flush=True)
        fits[name] = fit_model(model, blocks, max_evals=int(args.max_evals))
    per_block_fo = {}
    if "first-order" in wanted:  # each block with its own first-order fit (the most a first order can do)
        for b in blocks:
            per_block_fo[b.label] = fit_model(FIRST_ORDER, [b], max_evals=int(args.max_evals)).as_dict()
    doc: dict = {"tlog": path.name, "blocks": [{"label": b.label, "axis": b.axis,
                                                 "excitation_rms_deg": math.degrees(b.excitation_rms)}
                                                for b in blocks],
                 "fits": {k: v.as_dict() for k, v in fits.items()}, "first_order_per_block": per_block_fo}
    best = min(fits, key=lambda k: fits[k].residual) if fits else None
    doc["best"] = best
    if best is not None and "first-order" in fits:
        doc["best_over_first_order"] = fits[best].residual / fits["first-order"].residual
    if "ardupilot" in fits and log.target:
        from gcs.control.identification import ResponseModel, block_residuals
        from sitl_vehicle.response import ResponseParams, simulate_axis

        fit = fits["ardupilot"]
        target_model = ResponseModel("ardupilot shaped target", (), (), lambda p, tc, c, f, to, d: simulate_axis(
            ResponseParams(*p), tc, c, f, to, d, target=True))
        tblocks = attitude_blocks(schedule, log.setpoints, log.target) if len(schedule) > 3 else []
        doc["shaped_target_vs_attitude_target"] = block_residuals(
            target_model, tuple(fit.params.values()), fit.delay_s, tblocks)
    thrust = None
    labels = [label for label, _ in schedule]
    if "thrust_doublet" in labels and log.position:
        i = labels.index("thrust_doublet")
        t0, t1 = schedule[i][1] - 2.0, schedule[i + 1][1] if i + 1 < len(schedule) else schedule[i][1] + 4.0
        att = log.attitude
        tilt = (att["t"], np.cos(att["roll"]) * np.cos(att["pitch"]))
        thrust = fit_thrust_map(log.setpoints["t"], log.setpoints["thrust"], log.position["t"],
                                log.position["vz"], t0, t1, tilt=tilt)
    doc["thrust"] = thrust.as_dict() if thrust else None
    drag = None
    if log.position and "vx" in log.position and log.attitude:  # beyond eq. (1): the airframe's air drag
        from gcs.control.identification import fit_translational_drag

        t_first, t_last = float(log.setpoints["t"][0]), float(log.setpoints["t"][-1])
        fit = fit_translational_drag(log.attitude, log.position, t_first + 5.0, t_last - 5.0)
        if fit is not None and fit.speed_rms_m_s >= 0.1:  # standing still shows no drag
            drag = fit
    doc["drag"] = drag.as_dict() if drag else None
    ages = {}
    for name, cols in (("ATTITUDE", log.attitude), ("LOCAL_POSITION_NED", log.position),
                       ("ATTITUDE_TARGET", log.target)):
        if cols and "boot_s" in cols:
            age = telemetry_age(cols["t"], cols["boot_s"])
            ages[name] = age.as_dict() if age else None
    doc["telemetry_age"] = ages
    _print_table(doc, blocks)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "identify.json").write_text(json.dumps(doc, indent=2) + "\n")
    print(f"wrote {out / 'identify.json'}")
    if args.config_out and "first-order" in fits:
        fo = fits["first-order"]
        lines = [f"# gcs identify {path.name}: first-order + delay fit (T {fo.params['time_constant_s']:.3f} s, "
                 f"gain {fo.params['gain']:.2f}, delay {fo.delay_s * 1e3:.0f} ms, residual {fo.residual:.1%})"]
        if thrust:
            lines.append(f"# hover thrust {thrust.hover_thrust:.3f} (gcs fly --hover-thrust)")
        lines += ["[controller]", f"attitude_lag = {fo.params['time_constant_s']:.4f}"]
        if drag:
            lines.append(f"drag = {drag.drag_per_s:.4f}  # linear air drag [1/s] (--drag)")
        lines.append("")
        Path(args.config_out).write_text("\n".join(lines))
        print(f"wrote {args.config_out}")
    return doc


def _print_table(doc: dict, blocks) -> None:
    fits = doc["fits"]
    names = list(fits)
    head = f"{'block':28s} {'exc. RMS':>8s}" + "".join(f" {n:>13s}" for n in names)
    if doc["first_order_per_block"]:
        head += f" {'1st-order own':>13s}"
    print("attitude residual, RMS(model - ATTITUDE) / RMS(excitation), one parameter set per model:")
    print(head)
    for b in blocks:
        row = f"{b.label:28s} {math.degrees(b.excitation_rms):7.2f}°"
        row += "".join(f" {fits[n]['per_block'][b.label]:13.1%}" for n in names)
        if doc["first_order_per_block"]:
            row += f" {doc['first_order_per_block'][b.label]['residual']:13.1%}"
        print(row)
    print(f"{'all blocks':28s} {'':8s}" + "".join(f" {fits[n]['residual']:13.1%}" for n in names))
    for n in names:
        f = fits[n]
        params = ", ".join(f"{k} {v:.4g}" for k, v in f["params"].items())
        print(f"  {n}: {params}, delay {f['delay_s'] * 1e3:.1f} ms")
    if doc.get("best"):
        ratio = doc.get("best_over_first_order")
        extra = f" ({ratio:.2f} x the first-order residual)" if ratio is not None else ""
        print(f"best: {doc['best']}{extra}")
    if doc.get("shaped_target_vs_attitude_target"):
        print("ardupilot model's shaped target against ATTITUDE_TARGET: " + ", ".join(
            f"{k} {v:.1%}" for k, v in doc["shaped_target_vs_attitude_target"].items()))
    if doc.get("thrust"):
        t = doc["thrust"]
        print(f"thrust: a_up = {t['slope_m_s2']:.2f} m/s^2 x thrust cos(tilt) {t['intercept_m_s2']:+.2f} m/s^2, "
              f"hover thrust {t['hover_thrust']:.3f}, lag {t['delay_s'] * 1e3:.0f} ms, "
              f"residual {t['residual_m_s2']:.2f} m/s^2")
    if doc.get("drag"):
        d = doc["drag"]
        print(f"air drag: {d['drag_per_s']:.3f} 1/s (acceleration -c v; residual {d['residual_m_s2']:.3f} m/s^2, "
              f"{d['residual_without_drag_m_s2']:.3f} without drag; RMS speed {d['speed_rms_m_s']:.2f} m/s; --drag)")
    for name, age in doc["telemetry_age"].items():
        if age:
            print(f"telemetry age beyond the freshest {name}: median {age['median_s'] * 1e3:.1f} ms, "
                  f"p90 {age['p90_s'] * 1e3:.1f} ms, p99 {age['p99_s'] * 1e3:.1f} ms, max {age['max_s'] * 1e3:.0f} ms")


def cmd_identify(args: argparse.Namespace) -> int:
    """Entry of ``gcs identify``."""
    run_identify(args)
    return 0
