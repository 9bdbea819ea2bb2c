"""Noise robustness (docs/noise.md): the onboard command filter, the ground's analytic rate feed-forward,
and the closed loop with white position noise.

The filter is checked against the closed-form solution of its ODE, the feed-forward against a central
difference of the noise-free law along eq. (7), the closed loop against the targets of docs/noise.md
(the paper's Section 5 mission, errors against the true position).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from gcs.control.backstepping import BacksteppingGains, law_derivative, smooth_backstepping
from gcs.control.controller import attitude_rates_from_inputs
from gcs.control.predictor import drag_compensated_bias, predicted_horizontal_accel, predictor_step
from gcs.control.reduced_model import attitude_from_inputs, inputs_from_attitude
from gcs.control.stability import paper_predictor_gain
from gcs.control.trajectory import LemniscateMission
from gcs.sim.offline import SimulationConfig, simulate
from sitl_vehicle.onboard import (
    AttitudeReference,
    AttitudeTarget,
    FirstOrderShaping,
    command_filter_step,
    eq3_reference,
)
from sitl_vehicle.params import OnboardGains
from tests.support.commands import flight_commands

W = 50.0  # rad/s
DT = 1e-3


def _target(roll: float, pitch: float = 0.0, yaw: float = 0.0, rates=None) -> AttitudeTarget:
    return AttitudeTarget(roll, pitch, yaw, rates, 0.0)


# ------------------------------------------------------------------------------------ command filter
@pytest.mark.unit
def test_command_filter_step_response_is_the_critically_damped_solution():
    """A unit step of the target from rest: x = 1 - (1 + w t) e^-wt, x' = w^2 t e^-wt, x'' = w^2 (1 - w t) e^-wt."""
    x, v, u = 0.0, 0.0, 1.0
    for k in range(1, 301):
        x, v, a, u = command_filter_step(x, v, u, 0.0, W, DT, False)
        t = k * DT
        decay = math.exp(-W * t)
        assert x == pytest.approx(1.0 - (1.0 + W * t) * decay, abs=1e-12)
        assert v == pytest.approx(W * W * t * decay, abs=1e-9)
        assert a == pytest.approx(W * W * (1.0 - W * t) * decay, abs=1e-7)
        assert u == 1.0


@pytest.mark.unit
def test_filter_with_rate_input_follows_a_ramp_setpoint_stream_as_the_closed_form():
    """Setpoints of a ramp a t with their rate a, one per step through AttitudeReference (filter mode), the
    filter at rest when the ramp starts (e0 = 0, e0' = -a): theta_f' = a - a (1 - w s) e^-ws,
    theta_f'' = a w (2 - w s) e^-ws after s of ramp; then the rate is exact and the acceleration 0 (no lag).
    The angle eq. (3) gets is the received one."""
    a = 0.4  # rad/s
    ref = AttitudeReference(mode="filter", omega_rad_s=W)
    ref.receive(0.0, _target(0.0, rates=(0.0, 0.0, 0.0)))
    ref.advance(DT)  # the filter starts at the first target, at its rate (0)
    for k in range(1, 400):
        angle = a * (k - 1) * DT
        ref.receive(k * DT, _target(angle, rates=(a, 0.0, 0.0)))
        out = ref.advance(DT)
        s = k * DT  # the filter has integrated k steps of the ramp
        decay = math.exp(-W * s)
        assert out.angles[0] == angle
        assert out.rates[0] == pytest.approx(a - a * (1.0 - W * s) * decay, abs=1e-12)
        assert out.accels[0] == pytest.approx(a * W * (2.0 - W * s) * decay, abs=1e-9)
    assert out.rates[0] == pytest.approx(a, abs=1e-6) and abs(out.accels[0]) < 1e-4


@pytest.mark.unit
def test_filter_without_rate_input_lags_a_ramp_by_two_over_omega():
    """filter-angle: x'' + 2w x' + w^2 x = w^2 a t gives x = a (t - 2/w) + (2a/w + a t) e^-wt; with the target held
    between setpoints (one step), to within a dt."""
    a = 0.4
    x, v = 0.0, 0.0
    for k in range(0, 400):
        x, v, _, _ = command_filter_step(x, v, a * k * DT, 0.0, W, DT, False)
        t = (k + 1) * DT
        exact = a * (t - 2.0 / W) + (2.0 * a / W + a * t) * math.exp(-W * t)
        assert x == pytest.approx(exact, abs=a * DT)
    assert v == pytest.approx(a, rel=1e-3)


@pytest.mark.unit
def test_the_yaw_axis_wraps_through_pi():
    """A heading target just across +-pi from the filter: the short way round, angles kept in (-pi, pi]."""
    x, v, a, u = command_filter_step(3.10, 0.0, -3.10, 0.0, W, DT, True)
    assert v > 0.0 and -math.pi < x <= math.pi and u == -3.10  # toward +pi (the short way): increasing
    for _ in range(500):
        x, v, a, u = command_filter_step(x, v, u, 0.0, W, DT, True)
    assert x == pytest.approx(-3.10, abs=1e-6)


@pytest.mark.unit
def test_difference_mode_is_the_received_reference_and_the_filter_does_not_amplify_noise():
    """difference: advance() is the reference itself (the paper's reading), and setpoints without rates are
    differenced twice: white angle noise of sigma s gives theta_d'' of RMS sqrt(6) s / dt^2.  filter-angle:
    the same setpoints give a small fraction of that (the filter's w^2 scale instead of 1/dt^2)."""
    rng = np.random.default_rng(1)
    filt = AttitudeReference(mode="filter-angle", omega_rad_s=W)
    plain = AttitudeReference(mode="difference")
    acc_f, acc_d = [], []
    sigma = 1e-3
    for k in range(2000):
        target = _target(sigma * rng.standard_normal())  # no rates: differencing differences the angles
        filt.receive(k * DT, target)
        plain.receive(k * DT, target)
        assert plain.advance(DT) is plain
        got = filt.advance(DT)
        assert got.angles == plain.angles  # the angle is the received one in both modes
        acc_f.append(got.accels[0])
        acc_d.append(plain.accels[0])
    rms = lambda v: float(np.sqrt(np.mean(np.square(v[100:]))))  # noqa: E731
    assert rms(acc_d) == pytest.approx(math.sqrt(6.0) * sigma / DT**2, rel=0.1)
    assert rms(acc_f) < 0.02 * rms(acc_d)


@pytest.mark.unit
def test_attitude_response_stages_take_the_received_roll_and_pitch_and_the_filters_yaw():
    """With --attitude-response (a first-order stage), roll and pitch are the stage's output of the received
    target, exactly as without the filter; yaw (unshaped) comes from the command filter."""
    shaping_f, shaping_d = FirstOrderShaping(0.15), FirstOrderShaping(0.15)
    filt = AttitudeReference(mode="filter", omega_rad_s=W)
    plain = AttitudeReference(mode="difference")
    for k in range(200):
        target = _target(0.1, -0.05, 0.3 * (k > 50), rates=(0.0, 0.0, 0.0))
        filt.receive(k * DT, target)
        plain.receive(k * DT, target)
        a = eq3_reference(filt, shaping_f, DT)
        b = eq3_reference(plain, shaping_d, DT)
        assert (a.angles[:2], a.rates[:2], a.accels[:2]) == (b.angles[:2], b.rates[:2], b.accels[:2])
    assert a.angles[2] == 0.3 and 0.0 < a.rates[2]  # yaw: the received angle, the filter's rate (still moving)
    assert b.rates[2] == 0.0


# ------------------------------------------------------------------------------------ ground rate feed-forward
def _law_along_eq7(h: float, ap0, inj, k, u):
    """a_p(t0 + h) by eq. (7) with the inputs u and the injection held (exact for a held input)."""
    new, _, _ = predictor_step(ap0, inj, (0.0,) * 4, u[0], u[1], u[2], u[3], 0.0, 0.0, k, 0.0, 9.81, h, False,
                               (0.0,) * 4)
    return new


def _off_trajectory(t0: float, tau: float):
    """(mission, k, b, c, a_d(t0) to order 3, a predicted state off the trajectory, a nonzero injected error)."""
    mission = LemniscateMission()
    k = (paper_predictor_gain(tau),) * 8
    gains = BacksteppingGains()
    d = mission.derivatives(t0 + tau, order=3)
    ap0 = (d[0][2] + 0.03, d[0][3] + 0.2, d[1][2] - 0.05, 0.1, d[0][0] - 0.04, d[0][1] + 0.02,
           d[1][0] + 0.03, d[1][1] - 0.06)
    inj = (0.002, -0.01, 0.003, 0.004, -0.001, 0.002, -0.005, 0.004)
    return mission, k, gains.b, gains.c, d, ap0, inj


@pytest.mark.unit
@pytest.mark.parametrize("t0", [9.0, 17.3, 31.0])
def test_law_derivative_is_the_derivative_of_the_law_along_eq7(t0):
    """law_derivative (nu_z', u2') against a central difference (h = 1e-5 s) of eq. (15) evaluated on a_p(t)
    moving by eq. (7) (inputs and injected error held) and on a_d(t) = s_d(t + tau)."""
    tau = 0.1
    mission, k, b, c, d, ap0, inj = _off_trajectory(t0, tau)
    k1e_z, k1e_psi, k3e_x, k3e_y = k[0] * inj[0], k[1] * inj[1], k[4] * inj[4], k[5] * inj[5]

    def law(t, ap):
        dd = mission.derivatives(t + tau, order=2)
        return smooth_backstepping(dd[0], dd[1], dd[2], ap, k1e_z, k1e_psi, k3e_x, k3e_y, b, c, 9.81, False,
                                   (0.0,) * 4)

    out = law(t0, ap0)
    u = (out[0], out[1], out[2], out[3])  # the law's input, held over the difference
    h = 1e-5
    plus, minus = law(t0 + h, _law_along_eq7(h, ap0, inj, k, u)), law(t0 - h, _law_along_eq7(-h, ap0, inj, k, u))
    dot = law_derivative(d[0], d[1], d[2], d[3], ap0, k1e_z, k1e_psi, k3e_x, k3e_y, k[2] * inj[2], k[6] * inj[6],
                         k[7] * inj[7], b, c, 9.81, False, (0.0,) * 4, (0.0,) * 4, 0.0)
    for j, idx in ((0, 0), (1, 2), (2, 3)):  # nu_z', u2x', u2y'
        fd = (plus[idx] - minus[idx]) / (2.0 * h)
        assert dot[j] == pytest.approx(fd, rel=1e-5, abs=1e-8), j
    assert dot[3] == pytest.approx(ap0[3] + k1e_psi)
    # and the eq. (4) angles' rates from it
    rates = attitude_rates_from_inputs(out[2], out[3], dot[1], dot[2])
    for j in range(2):
        fd = (attitude_from_inputs(plus[2], plus[3])[j] - attitude_from_inputs(minus[2], minus[3])[j]) / (2.0 * h)
        assert rates[j] == pytest.approx(fd, rel=1e-5, abs=1e-8)


@pytest.mark.unit
@pytest.mark.parametrize("t0", [9.0, 23.7])
def test_with_a_modelled_attitude_lag_the_law_derivative_follows_the_lagging_prediction(t0):
    """With the attitude lag of B4 (and the bias state of B2) eq. (7)'s a_p4 accelerates as the predicted
    attitude does, not as the law asks: law_derivative given that acceleration (the predictor's own,
    predicted_horizontal_accel) is the central difference of the law along the lag-aware prediction; without
    it, it is not (the lead of docs/robust.md multiplies this rate by T).  (With B6's drag the law's z is
    exact only to c v_z / g, see drag_compensated_bias, so the drag is left out here.)"""
    tau, lag, drag, g = 0.13, 0.19, 0.0, 9.81
    mission, k, b, c, d, ap0, inj = _off_trajectory(t0, tau)
    bias = (0.05, 0.0, -0.03, 0.02)  # the bias state, held
    attitude = (0.08, -0.05)  # the predicted (lagging) roll, pitch: not the law's
    k1e_z, k1e_psi, k3e_x, k3e_y = k[0] * inj[0], k[1] * inj[1], k[4] * inj[4], k[5] * inj[5]

    def law(t, ap):
        dd = mission.derivatives(t + tau, order=2)
        return smooth_backstepping(dd[0], dd[1], dd[2], ap, k1e_z, k1e_psi, k3e_x, k3e_y, b, c, g, True,
                                   drag_compensated_bias(bias, ap, drag))

    out = law(t0, ap0)

    def along(h):  # a_p(t0 + h) by the lag-aware eq. (7), the law's command and the injection held
        new, _, _ = predictor_step(ap0, inj, bias, out[0], out[1], out[2], out[3], *attitude, k, lag, g, h,
                                   False, (0.0,) * 4, drag)
        return new

    h = 1e-5
    plus, minus = law(t0 + h, along(h)), law(t0 - h, along(-h))
    fd = [(plus[i] - minus[i]) / (2.0 * h) for i in (0, 2, 3)]
    lagged = inputs_from_attitude(*attitude)
    acc = predicted_horizontal_accel(ap0, inj, bias, out[0], lagged[0], lagged[1], k, g, drag)
    args = (d[0], d[1], d[2], d[3], ap0, k1e_z, k1e_psi, k3e_x, k3e_y, k[2] * inj[2], k[6] * inj[6],
            k[7] * inj[7], b, c, g, True, drag_compensated_bias(bias, ap0, drag), (0.0,) * 4, drag)
    with_accel = law_derivative(*args, True, *acc)
    for j in range(3):  # nu_z', u2x', u2y'
        assert with_accel[j] == pytest.approx(fd[j], rel=1e-5, abs=1e-7), j
    without = law_derivative(*args)  # a_p4' = v + K4 e_p4: the law's own acceleration, not the prediction's
    assert max(abs(without[j] - fd[j]) for j in (1, 2)) > 100 * max(abs(with_accel[j] - fd[j]) for j in (1, 2))


@pytest.mark.sim
def test_the_sent_rates_are_the_derivative_of_the_sent_angles_without_noise():
    """Noise-free closed loop (the paper's mission, 1 kHz, lemniscate under way 6-13.5 s): the rate feed-forward
    the ground sends matches a central difference of the angles it sends to 2 % of the rate's RMS.  What is
    left is the derivative of the injected error e_p(t - tau), which the analytic rate leaves out by design
    (it is where the measurement noise is)."""
    cmd = flight_commands(SimulationConfig(duration_s=13.5))
    t = cmd[:, 0]
    window = (t > 6.0) & (t < 13.4)
    for angle, rate in ((1, 3), (2, 4)):
        fd = np.gradient(cmd[:, angle], t)
        err = (cmd[:, rate] - fd)[window]
        scale = np.sqrt(np.mean(cmd[window, rate] ** 2))
        assert scale > 0.02  # rad/s: the vehicle is manoeuvring
        assert np.sqrt(np.mean(err**2)) < 0.02 * scale


# ------------------------------------------------------------------------------------ closed loop
def _run(noise_m: float, reference: str = "filter"):
    return simulate(SimulationConfig(noise_pos_m=noise_m, onboard=OnboardGains(reference=reference)))


@pytest.mark.sim
def test_one_centimetre_of_white_position_noise_stays_bounded_and_within_two_millimetres():
    """Paper scheme, defaults, 50 s, sigma = 1 cm on (x, y, z) at every 1 kHz measurement: bounded, RMS of the
    TRUE position error over 5-45 s at most 2 mm (before the filter and the analytic feed-forward it diverged at
    1.2 s)."""
    m = _run(0.01).metrics
    assert m.bounded, m.failure
    assert m.rms_position_error_m <= 2e-3
    assert m.max_tilt_deg < 15.0


@pytest.mark.sim
@pytest.mark.parametrize("reference", ["filter", "difference"])
def test_noise_free_section5_stays_within_twice_the_paper_reproduction(reference):
    """Without noise, both ways of getting eq. (3)'s references stay within 2x of the 0.044 mm the paper's
    reading (differencing, with differenced ground rates) reproduced."""
    m = _run(0.0, reference).metrics
    assert m.bounded, m.failure
    assert m.rms_position_error_m <= 2.0 * 0.044e-3
    assert m.max_tilt_deg == pytest.approx(8.1, abs=0.2)


# ------------------------------------------------------------------------------------ options
@pytest.mark.unit
def test_sitl_options_and_parameters_select_the_reference():
    """--onboard-reference / --reference-omega become SIM_ATT_REF / SIM_ATT_REF_W, which the vehicle applies in
    flight (a parameter set changes the reference mode of the running autopilot); out of range is refused."""
    from sitl_vehicle.autopilot import Autopilot
    from sitl_vehicle.cli import UsageError, settings_from_args
    from sitl_vehicle.flavour import FLAVOURS
    from sitl_vehicle.paramtable import ParamError, ParamTable

    params = dict(settings_from_args(["--onboard-reference", "difference", "--reference-omega", "80"]).params)
    assert params["SIM_ATT_REF"] == 2 and params["SIM_ATT_REF_W"] == 80.0
    table = ParamTable()
    assert table.onboard_gains().reference == "filter" and table.onboard_gains().reference_omega_rad_s == 50.0
    table.set("SIM_ATT_REF", 1)
    assert table.onboard_gains().reference == "filter-angle"
    with pytest.raises(ParamError):
        table.set("SIM_ATT_REF", 3)
    ap = Autopilot(FLAVOURS["ardupilot"], ParamTable())
    assert ap.reference.mode == "filter"
    ap.set_param("SIM_ATT_REF", 2)
    ap.set_param("SIM_ATT_REF_W", 30.0)
    assert ap.reference.mode == "difference" and ap.reference.omega_rad_s == 30.0
    with pytest.raises(UsageError, match="onboard-reference"):
        settings_from_args(["--onboard-reference", "bogus"])
    with pytest.raises(UsageError):
        settings_from_args(["--param", "SIM_ATT_REF=7"])


@pytest.mark.sim
def test_simulate_takes_the_reference_options_and_refuses_a_bad_one(tmp_path, capsys):
    """gcs simulate --onboard-reference/--reference-omega reach the vehicle's OnboardGains (summary.json); a bad
    [onboard] reference in a config file is one line and exit 2."""
    import json

    from gcs.cli import main

    out = tmp_path / "run"
    code = main(["simulate", "--duration", "6", "--onboard-reference", "filter-angle", "--reference-omega", "70",
                 "--no-figures", "--quiet", "--out", str(out)])
    summary = json.loads((out / "summary.json").read_text())
    assert code == 0 and summary["onboard_gains"]["reference"] == "filter-angle"
    assert summary["onboard_gains"]["reference_omega_rad_s"] == 70.0
    config = tmp_path / "bad.toml"
    config.write_text('[onboard]\nreference = "guess"\n')
    capsys.readouterr()
    assert main(["simulate", "--config", str(config), "--out", str(tmp_path / "bad")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "reference" in err[0]


@pytest.mark.unit
def test_demo_passes_the_reference_options_to_the_sitl(tmp_path):
    """gcs demo --onboard-reference/--reference-omega start the SITL with the same options."""
    from gcs.cli import build_parser
    from gcs.cli.demo import _vehicle_child

    args = build_parser().parse_args(["demo", "--onboard-reference", "difference", "--reference-omega", "40"])
    argv = _vehicle_child(args, tmp_path, 14560, 1, "ardupilot", None).argv
    assert argv[argv.index("--onboard-reference") + 1] == "difference"
    assert float(argv[argv.index("--reference-omega") + 1]) == 40.0
    default = _vehicle_child(build_parser().parse_args(["demo"]), tmp_path, 14560, 1, "ardupilot", None).argv
    assert "--onboard-reference" not in default  # the SITL's own default (filter)
