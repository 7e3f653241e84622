"""The cascaded PD (SPEC section 3) on known cases, both vehicles."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from controller_nodes.base import Controller
from controller_nodes.pd import PDController, PDGains, default_gains_path, tunable_names
from controller_nodes.runner import run
from runlog.metrics import settling_time_normalized
from sim_node.params import VehicleParams

TAILS = pytest.mark.parametrize("tail", [False, True], ids=["no_tail", "tail"])


def _state(vehicle: VehicleParams, **values: float) -> np.ndarray:
    s = np.zeros(vehicle.state_dim)
    for name, value in values.items():
        s[vehicle.state_names.index(name)] = value
    return s


def _pd(tail: bool, **gains: float) -> PDController:
    vehicle = VehicleParams.for_tail(tail)
    return PDController(vehicle, replace(PDGains.thesis(tail), **gains))


# --- erratum 3.18 -------------------------------------------------------------------------
@TAILS
def test_printed_eq_3_18_diverges_and_the_fixed_law_settles(tail: bool) -> None:
    vehicle = VehicleParams.for_tail(tail)
    start = _state(vehicle, p_x=2.0)
    printed = run(_pd(tail, printed_eq_3_18=True), start, 4.0)
    assert printed.terminated, "the printed sign should fly the vehicle out of the 10 m box"
    assert abs(printed.states[-1, 0]) > 5.0
    fixed = run(_pd(tail), start, 4.0)
    assert not fixed.terminated
    assert np.hypot(*fixed.states[-1, :2]) < 0.02


# --- hover and loop signs -------------------------------------------------------------------
@TAILS
def test_hover_at_the_goal_gives_hover_thrust_and_no_torque(tail: bool) -> None:
    pd = PDController(VehicleParams.for_tail(tail))
    cmd = pd.compute(np.zeros(pd.vehicle.state_dim))
    assert cmd.shape == (pd.vehicle.command_dim,)
    np.testing.assert_allclose(cmd[:2], pd.vehicle.hover_thrust, rtol=1e-12)
    if tail:
        assert cmd[2] == pytest.approx(0.0, abs=1e-12)
    assert isinstance(pd, Controller)


@TAILS
@pytest.mark.parametrize("name", ["p_x", "v_x"])
def test_positive_x_error_tilts_ccw_toward_minus_x(tail: bool, name: str) -> None:
    pd = _pd(tail)
    error = _state(pd.vehicle, **{name: 0.5})
    _, theta_des = pd.outer_loop(error)
    assert theta_des > 0, "p_x > 0 must ask for a CCW tilt (f_x = -f sin theta points to -x)"
    cmd = pd.compute(error)
    assert cmd[1] > cmd[0], "a CCW torque needs f_r > f_l (3.14)"
    printed = _pd(tail, printed_eq_3_18=True)
    assert printed.outer_loop(error)[1] < 0, "the printed 3.18 tilts the other way"


@TAILS
@pytest.mark.parametrize("name", ["p_y", "v_y"])
def test_positive_y_error_reduces_thrust(tail: bool, name: str) -> None:
    pd = _pd(tail)
    cmd = pd.compute(_state(pd.vehicle, **{name: 0.3}))
    assert cmd[0] + cmd[1] < 2 * pd.vehicle.hover_thrust
    assert cmd[0] == pytest.approx(cmd[1]), "a vertical error alone needs no torque"
    cmd = pd.compute(_state(pd.vehicle, **{name: -0.3}))
    assert cmd[0] + cmd[1] > 2 * pd.vehicle.hover_thrust


@TAILS
@pytest.mark.parametrize("name", ["theta", "omega"])
def test_attitude_loop_opposes_positive_tilt(tail: bool, name: str) -> None:
    pd = _pd(tail)
    cmd = pd.compute(_state(pd.vehicle, **{name: 0.2}))
    assert cmd[1] < cmd[0], "theta > 0 (or omega > 0) needs a CW torque: f_r < f_l"


@TAILS
def test_thrust_keeps_its_vertical_projection(tail: bool) -> None:
    """3.17: f cos(theta) = f_y,des; the torque does not change the sum."""
    pd = _pd(tail)
    theta = 0.05  # small enough that the attitude torque does not saturate a rotor
    cmd = pd.compute(_state(pd.vehicle, theta=theta))
    assert (cmd[0] + cmd[1]) * math.cos(theta) == pytest.approx(pd.vehicle.total_mass * pd.vehicle.g)


@TAILS
def test_theta_des_is_clipped(tail: bool) -> None:
    pd = _pd(tail, theta_max=0.3)
    assert pd.outer_loop(_state(pd.vehicle, p_x=4.0))[1] == pytest.approx(0.3)
    assert pd.outer_loop(_state(pd.vehicle, p_x=-4.0))[1] == pytest.approx(-0.3)


@TAILS
def test_closed_loop_tilts_positive_and_accelerates_toward_minus_x(tail: bool) -> None:
    """The Figure 6.3 text: from (2, 0) the vehicle tilts to the positive side, moves to -x."""
    vehicle = VehicleParams.for_tail(tail)
    traj = run(_pd(tail), _state(vehicle, p_x=2.0), 0.4)
    assert traj.states[-1, 2] > 0.05
    assert traj.states[-1, 3] < -0.1


# --- mixer 3.14 with attitude priority -----------------------------------------------------
@TAILS
def test_mixer_is_3_14_inside_the_rotor_limits(tail: bool) -> None:
    pd = _pd(tail)
    d = pd.vehicle.half_span
    f_l, f_r = pd.mix(7.0, 0.4)
    assert (f_l, f_r) == pytest.approx((3.5 - 0.4 / (2 * d), 3.5 + 0.4 / (2 * d)))


@TAILS
@pytest.mark.parametrize(("f", "tau"), [(-3.0, 0.5), (0.0, -0.5), (20.0, 0.8), (11.0, -1.5), (6.0, 9.0)])
def test_mixer_keeps_the_torque_when_a_rotor_saturates(tail: bool, f: float, tau: float) -> None:
    """Both rotors clipped to 0 (f <= 0) would leave the attitude uncontrolled: the torque wins."""
    pd = _pd(tail)
    v = pd.vehicle
    f_l, f_r = pd.mix(f, tau)
    assert 0.0 <= f_l <= v.f_max and 0.0 <= f_r <= v.f_max
    tau_max = v.f_max * v.half_span
    assert (f_r - f_l) * v.half_span == pytest.approx(min(max(tau, -tau_max), tau_max))


@TAILS
@pytest.mark.parametrize("corner", [(3.0, 3.0), (-3.0, 3.0), (3.0, -3.0), (-3.0, -3.0)])
def test_shipped_gains_fly_home_from_the_corners_of_the_start_box(tail: bool, corner) -> None:
    vehicle = VehicleParams.for_tail(tail)
    traj = run(PDController(vehicle), _state(vehicle, p_x=corner[0], p_y=corner[1]), 4.0)
    assert not traj.terminated
    assert np.hypot(*traj.states[-1, :2]) < 0.05


# --- tail extension 5.4-5.6 ------------------------------------------------------------------
ZERO_TAIL = {"k_ptheta_tail": 0.0, "k_dtheta_tail": 0.0, "k_pphi": 0.0, "k_dphi": 0.0}


def _tail_error(vehicle: VehicleParams) -> np.ndarray:
    # A tilt error (theta_des != theta) and every tail input non-zero, small enough not to saturate.
    return _state(vehicle, p_x=0.2, theta=0.05, omega=0.3, phi=0.1, phi_dot=-0.4)


@pytest.mark.parametrize(
    ("gain", "term"),
    [
        ("k_ptheta_tail", lambda td, e: -(td - e[2])),  # 5.4, proportional part
        ("k_dtheta_tail", lambda td, e: e[5]),  # 5.4, derivative part: -(-K omega)
        ("k_pphi", lambda td, e: -td - e[6]),  # 5.5, proportional part
        ("k_dphi", lambda td, e: -e[7]),  # 5.5, derivative part
    ],
)
def test_tail_torque_term_by_term(gain: str, term) -> None:
    vehicle = VehicleParams.with_tail()
    e = _tail_error(vehicle)
    k = 0.7
    pd = PDController(vehicle, replace(PDGains.thesis(True), **{**ZERO_TAIL, gain: k}))
    _, theta_des = pd.outer_loop(e)
    assert theta_des != 0.0
    assert pd.compute(e)[2] == pytest.approx(k * term(theta_des, e), rel=1e-12)


def test_tail_torque_is_the_sum_5_6_and_leaves_the_rotors_alone() -> None:
    vehicle = VehicleParams.with_tail()
    e = _tail_error(vehicle)
    g = PDGains.thesis(True)
    pd = PDController(vehicle, g)
    _, td = pd.outer_loop(e)
    expected = -(g.k_ptheta_tail * (td - e[2]) - g.k_dtheta_tail * e[5]) + (g.k_pphi * (-td - e[6]) - g.k_dphi * e[7])
    cmd = pd.compute(e)
    assert abs(expected) < vehicle.tail_torque_max
    assert cmd[2] == pytest.approx(expected, rel=1e-12)
    no_tail_gains = PDController(vehicle, replace(g, **ZERO_TAIL)).compute(e)
    np.testing.assert_allclose(cmd[:2], no_tail_gains[:2], rtol=1e-12)
    assert no_tail_gains[2] == 0.0


def test_tail_torque_saturates_at_its_limit() -> None:
    pd = _pd(True, k_dphi=100.0)
    e = _state(pd.vehicle, phi_dot=1.0)
    assert pd.compute(e)[2] == -pd.vehicle.tail_torque_max
    assert pd.compute(-e)[2] == pd.vehicle.tail_torque_max


# --- goal points by shifting coordinates -----------------------------------------------------
@TAILS
def test_flies_to_a_goal_other_than_the_origin(tail: bool) -> None:
    vehicle = VehicleParams.for_tail(tail)
    traj = run(PDController(vehicle), _state(vehicle, p_x=3.0), 4.0, goal=(1.0, -1.0))
    assert not traj.terminated
    assert np.hypot(traj.states[-1, 0] - 1.0, traj.states[-1, 1] + 1.0) < 0.01
    assert np.hypot(*traj.errors[-1, :2]) < 0.01


# --- gains: validation and YAML ---------------------------------------------------------------
@pytest.mark.parametrize(
    ("values", "message"),
    [
        ({"k_px": math.nan}, "k_px must be a finite number"),
        ({"k_dy": math.inf}, "k_dy must be a finite number"),
        ({"k_ptheta": "fast"}, "k_ptheta must be a finite number"),
        ({"k_dx": True}, "k_dx must be a finite number"),
        ({"theta_max": 2.0}, "theta_max must be in"),
        ({"theta_max": 0.0}, "theta_max must be in"),
        ({"printed_eq_3_18": 1}, "printed_eq_3_18 must be a bool"),
    ],
)
def test_gains_are_validated(values: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        PDGains(**values)


@TAILS
def test_yaml_round_trip_ros_parameters_layout(tail: bool, tmp_path) -> None:
    g = replace(PDGains.thesis(tail), k_px=1.234567890123, theta_max=0.55)
    path = tmp_path / "g.yaml"
    g.to_yaml(path, provenance="line one\nline two")
    text = path.read_text()
    assert text.startswith("# line one\n# line two\npd_controller:\n  ros__parameters:\n")
    assert PDGains.from_yaml(path) == g
    assert np.array_equal(PDGains.from_vector(g.as_vector(tail), tail, base=g).as_vector(tail), g.as_vector(tail))
    assert len(g.as_vector(tail)) == len(tunable_names(tail))


def test_yaml_flat_and_wildcard_layouts(tmp_path) -> None:
    flat = tmp_path / "flat.yaml"
    flat.write_text("k_px: 2.5\nk_dx: 1.5\nuse_sim_time: true\n")
    g = PDGains.from_yaml(flat)
    assert (g.k_px, g.k_dx, g.k_py) == (2.5, 1.5, PDGains().k_py)
    wild = tmp_path / "wild.yaml"
    wild.write_text("/**:\n  ros__parameters:\n    k_py: 7.0\n")
    assert PDGains.from_yaml(wild).k_py == 7.0


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("pd_controller:\n  ros__parameters:\n    k_px: 1.0\n    k_pz: 2.0\n", r"unknown PD gain\(s\) \['k_pz'\]"),
        ("k_px: 1.0\nkpx: 2.0\n", r"unknown PD gain\(s\) \['kpx'\]"),
        ("k_px: [1.0\n", "not valid YAML"),
        ("pd_controller:\n  ros__parameters:\n    k_px: .nan\n", "k_px must be a finite number"),
        ("k_dx: .inf\n", "k_dx must be a finite number"),
        ("k_dx: fast\n", "k_dx must be a finite number"),
        ("- 1.0\n- 2.0\n", "expected a mapping"),
        ("", "expected a mapping"),
        ("pd_controller:\n  ros__parameters:\n", "ros__parameters must be a mapping"),
    ],
)
def test_bad_yaml_gives_a_clear_error_naming_the_file(tmp_path, text: str, message: str) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ValueError, match=message) as info:
        PDGains.from_yaml(path)
    assert str(path) in str(info.value)
    assert path.read_text() == text, "a bad file is reported, never rewritten"


@TAILS
def test_gains_for_the_other_vehicle_are_refused(tail: bool, tmp_path) -> None:
    """A gains file says which vehicle it is for (its ``tail`` key, the controller node's
    parameter): gains tuned for one vehicle fly the other badly (no-tail gains leave the tail passive)."""
    path = tmp_path / "g.yaml"
    PDGains.default(tail).to_yaml(path, tail=tail)
    assert f"tail: {str(tail).lower()}" in path.read_text()
    assert PDGains.from_yaml(path, tail=tail) == PDGains.from_yaml(path) == PDGains.default(tail)
    with pytest.raises(ValueError, match=f"gains for the vehicle {'with' if tail else 'without'} tail") as info:
        PDGains.from_yaml(path, tail=not tail)
    assert str(path) in str(info.value) and default_gains_path(not tail).name in str(info.value)
    assert f"tail: {str(tail).lower()}" in default_gains_path(tail).read_text()  # the shipped ones say it too
    path.write_text("tail: maybe\nk_px: 1.0\n")
    with pytest.raises(ValueError, match="tail must be true or false"):
        PDGains.from_yaml(path)


@TAILS
def test_a_partial_file_overrides_the_shipped_gains_of_its_vehicle(tail: bool, tmp_path) -> None:
    """A file giving some gains only works as a ROS parameter file does: it overrides the defaults the node
    would fly without it, the shipped gains of the vehicle, not Table 6.1's (with tail that would leave the
    tail gains 0, a passive tail nobody asked for)."""
    path = tmp_path / "g.yaml"
    path.write_text("k_px: 5.0\n")
    g = PDGains.load(path, tail)
    assert g == replace(PDGains.default(tail), k_px=5.0)
    assert PDGains.from_yaml(path, tail=tail) == g
    path.write_text(f"tail: {str(tail).lower()}\nk_px: 5.0\n")  # the file's own tail key names the vehicle too
    assert PDGains.from_yaml(path) == g


@pytest.mark.parametrize(
    ("text", "tail", "message"),
    [
        ("k_px: 1.0\nk_px: 2.0\n", None, r"key 'k_px' given twice"),
        ("k_dx: -0.5\n", None, r"gain k_dx must be >= 0 \(the signs are in the law\), got -0\.5"),
        ("k_pphi: 1.0\n", False, r"tail gain\(s\) \['k_pphi'\] set, but the vehicle flies without tail"),
        ("tail: false\nk_dphi: 0.2\n", None, r"tail gain\(s\) \['k_dphi'\] set, but the vehicle flies without"),
        ("a: " + "[" * 100_000 + "\n", None, r"nested too deeply to be a gains file"),
    ],
)
def test_more_bad_gains_files_are_refused_naming_the_file(tmp_path, text: str, tail: bool | None, message: str) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ValueError, match=message) as info:
        PDGains.from_yaml(path, tail=tail)
    assert str(path) in str(info.value) and "\n" not in str(info.value)


def test_tail_gains_may_be_negative_body_gains_not() -> None:
    assert PDGains.thesis(True).k_pphi < 0  # Table 6.1's own
    with pytest.raises(ValueError, match="k_ptheta must be >= 0"):
        replace(PDGains(), k_ptheta=-1.0)


def test_missing_gains_file(tmp_path) -> None:
    with pytest.raises(ValueError, match="cannot read gains file"):
        PDGains.from_yaml(tmp_path / "nope.yaml")


@TAILS
def test_shipped_gains_load(tail: bool) -> None:
    g = PDGains.default(tail)
    assert not g.printed_eq_3_18
    assert PDGains.from_yaml(default_gains_path(tail)) == g
    if not tail:
        assert g.as_vector(True)[6:].tolist() == [0.0] * 4, "the tail-free vehicle ships no tail gains"


@TAILS
def test_compute_is_the_law_written_out_for_any_input_type(tail: bool) -> None:
    """compute runs on Python floats (the graph's hot path): it must be SPEC section 3 exactly,
    saturation included, whatever sequence type the error state comes as."""
    pd = PDController(VehicleParams.for_tail(tail), PDGains.default(tail))
    v, k = pd.vehicle, pd.gains
    rng = np.random.default_rng(7)
    for scale in (0.1, 1.0, 5.0):  # 5: both rotors and the tail saturate
        for _ in range(50):
            e = rng.normal(scale=scale, size=v.state_dim)
            f, theta_des = pd.outer_loop(e)
            theta = math.remainder(e[2], math.tau)  # angles wrapped to (-pi, pi]
            tau = k.k_ptheta * (theta_des - theta) - k.k_dtheta * e[5]
            want = [min(max(x, 0.0), v.f_max) for x in pd.mix(f, tau)]
            if tail:
                tt = (-(k.k_ptheta_tail * (theta_des - theta) - k.k_dtheta_tail * e[5])
                      + k.k_pphi * (-theta_des - math.remainder(e[6], math.tau)) - k.k_dphi * e[7])
                want.append(min(max(tt, -v.tail_torque_max), v.tail_torque_max))
            for given in (e, e.tolist(), tuple(e.tolist())):
                got = pd.compute(given)  # type: ignore[arg-type]
                assert isinstance(got, np.ndarray) and got.shape == (v.command_dim,)
                assert got.tolist() == pytest.approx(want, abs=1e-12)


@TAILS
def test_a_pure_vertical_step_from_above_keeps_the_body_level(tail: bool) -> None:
    """From (0, 3) f_y,des < 0: its angle was beyond +-90 deg, clipped to +-theta_max by the sign of a
    near-zero f_x,des, so the desired tilt flipped between the limits (walkthrough 2026-12-22: 0.59 rad
    of tilt, 2.55 s to settle, a sideways drift). Now: no tilt, no drift; a horizontal demand still tilts."""
    v = VehicleParams.for_tail(tail)
    pd = PDController(v)
    x0 = np.zeros(v.state_dim)
    x0[:2] = (0.0, 3.0)
    traj = run(pd, x0, duration=4.0)
    assert np.max(np.abs(traj.states[:, 2])) < 1e-9 and np.max(np.abs(traj.states[:, 0])) < 1e-9
    assert settling_time_normalized(traj.times, traj.states[:, :2]) < 1.6
    e = np.zeros(v.state_dim)
    e[:2] = (2.0, 3.0)  # above and beside the goal: the full tilt toward it, as before
    assert pd.outer_loop(e)[1] == pytest.approx(pd.gains.theta_max)


def test_angles_are_wrapped() -> None:
    """theta = 2 pi - 0.2 is the attitude -0.2 (the simulator's angle is not wrapped): was, left the box."""
    v = VehicleParams.no_tail()
    x0 = np.zeros(6)
    x0[2] = -0.2
    ref = run(PDController(v), x0, duration=4.0)
    x0[2] = 2 * math.pi - 0.2
    turned = run(PDController(v), x0, duration=4.0)
    assert not turned.terminated
    np.testing.assert_allclose(turned.states[:, :2], ref.states[:, :2], atol=1e-6)
