"""Reference generator: derivatives, continuity, ramp-in, take-off, compiled == interpreted."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from pmrac_mav.config.scenario import (
    CircleReference,
    Figure8Reference,
    HoverReference,
    InitialConfig,
    StepReference,
    WaypointConfig,
    WaypointsReference,
    load_scenario,
)
from pmrac_mav.model.trajectory import (
    HDR,
    KIND_CODES,
    REF_SIZE,
    Trajectory,
    reference_at,
    trajectory_params,
)

SCENARIOS = Path(__file__).resolve().parents[1] / "configs" / "scenarios"

HOVER_START = InitialConfig(position_ned_m=(0.0, 0.0, -2.0))

FIG8 = Figure8Reference(center_ned_m=(1.0, -0.5, -2.0), amplitude_m=2.0, period_s=12.0,
                        ramp_s=6.0, heading_deg=30.0, yaw_deg=45.0)
CIRCLE = CircleReference(center_ned_m=(0.0, 0.0, -3.0), radius_m=1.5, period_s=10.0,
                         ramp_s=5.0, start_angle_deg=20.0, clockwise=False, yaw_deg=-90.0)
WPS = WaypointsReference(waypoints=(
    WaypointConfig(position_ned_m=(0.0, 0.0, -2.0), yaw_deg=0.0, time_s=1.0),
    WaypointConfig(position_ned_m=(2.0, 0.0, -2.5), yaw_deg=90.0, time_s=4.0),
    WaypointConfig(position_ned_m=(2.0, 3.0, -2.5), yaw_deg=170.0, time_s=6.5),
    WaypointConfig(position_ned_m=(0.0, 3.0, -1.0), yaw_deg=-170.0, time_s=9.0),
    WaypointConfig(position_ned_m=(0.0, 0.0, -2.0), yaw_deg=0.0, time_s=13.0),
))
WP_TIMES = [w.time_s for w in WPS.waypoints]


def traj(ref, initial=HOVER_START) -> Trajectory:
    return Trajectory.from_config(ref, initial)


def full(tr: Trajectory, t: float) -> np.ndarray:
    out = np.zeros(REF_SIZE)
    reference_at(tr.kind, tr.prm, t, out)
    return out


def unwrap_diff(a: float, b: float) -> float:
    d = a - b
    return d - 2 * math.pi * round(d / (2 * math.pi))


CASES = {
    "figure8": (FIG8, HOVER_START, 30.0),
    "circle": (CIRCLE, HOVER_START, 25.0),
    "waypoints": (WPS, HOVER_START, 15.0),
    "takeoff_figure8": (FIG8, InitialConfig(position_ned_m=(0.0, 0.0, 0.0), yaw_deg=-100.0,
                                            on_ground=True), 30.0),
}


@pytest.mark.parametrize("case", list(CASES))
def test_derivatives_match_finite_differences(case):
    ref, initial, t_end = CASES[case]
    tr = traj(ref, initial)
    h = 1e-5
    rng = np.random.default_rng(0)
    times = np.concatenate([rng.uniform(0.0, t_end, 400), np.linspace(h, t_end, 301)])
    for t in times:
        t = float(t)
        if t < 2 * h:
            continue
        m, c, p = full(tr, t - h), full(tr, t), full(tr, t + h)
        # velocity = d(position)/dt, acceleration = d(velocity)/dt (central differences)
        np.testing.assert_allclose(c[3:6], (p[0:3] - m[0:3]) / (2 * h), atol=2e-6, err_msg=f"v at t={t}")
        np.testing.assert_allclose(c[6:9], (p[3:6] - m[3:6]) / (2 * h), atol=2e-5, err_msg=f"a at t={t}")
        assert abs(c[10] - unwrap_diff(p[9], m[9]) / (2 * h)) < 2e-6, f"yaw rate at t={t}"


@pytest.mark.parametrize("case", list(CASES))
def test_continuity_on_a_fine_grid(case):
    ref, initial, t_end = CASES[case]
    tr = traj(ref, initial)
    dt = 1e-3
    rows = tr.sample(np.arange(0.0, t_end, dt))
    # position, velocity and acceleration change by O(dt) per step: no jumps anywhere
    assert np.max(np.abs(np.diff(rows[:, 0:9], axis=0))) < 20 * dt
    dyaw = np.diff(rows[:, 9])
    dyaw = dyaw - 2 * np.pi * np.round(dyaw / (2 * np.pi))
    assert np.max(np.abs(dyaw)) < 10 * dt


def test_waypoint_segment_boundaries():
    tr = traj(WPS)
    eps = 1e-9
    for wp in WPS.waypoints:
        before, at, after = full(tr, wp.time_s - eps), full(tr, wp.time_s), full(tr, wp.time_s + eps)
        np.testing.assert_allclose(at[0:3], wp.position_ned_m, atol=1e-12)
        for side in (before, after):
            np.testing.assert_allclose(side[0:3], at[0:3], atol=1e-7)    # position continuous
            np.testing.assert_allclose(side[3:6], 0.0, atol=1e-7)        # at rest at a waypoint
            np.testing.assert_allclose(side[6:9], 0.0, atol=1e-6)        # zero acceleration too
        assert abs(unwrap_diff(at[9], math.radians(wp.yaw_deg))) < 1e-12
    # hold the first waypoint before its time and the last after its time
    np.testing.assert_allclose(full(tr, 0.0)[0:3], WPS.waypoints[0].position_ned_m)
    np.testing.assert_allclose(full(tr, 100.0)[0:3], WPS.waypoints[-1].position_ned_m)
    np.testing.assert_allclose(full(tr, 100.0)[3:9], 0.0)


def test_waypoint_minimum_jerk_midpoint():
    tr = traj(WPS)
    t_mid = 0.5 * (WP_TIMES[0] + WP_TIMES[1])
    p, v, a, _ = tr.at(t_mid)
    np.testing.assert_allclose(p, [1.0, 0.0, -2.25], atol=1e-12)  # symmetric: half way at half time
    np.testing.assert_allclose(v, np.array([2.0, 0.0, -0.5]) * 1.875 / 3.0, atol=1e-12)  # 15/8 * d/T
    np.testing.assert_allclose(a, 0.0, atol=1e-12)


def test_waypoint_yaw_takes_shorter_way():
    tr = traj(WPS)
    # 170 deg -> -170 deg turns 20 deg through 180 deg, not 340 deg through 0
    t_mid = 0.5 * (WP_TIMES[2] + WP_TIMES[3])
    assert abs(abs(tr.at(t_mid)[3]) - math.pi) < 1e-9
    assert tr.yaw_rate(t_mid) > 0.0
    for t in np.linspace(0.0, 15.0, 301):
        assert -math.pi <= tr.at(t)[3] < math.pi


@pytest.mark.parametrize("ref", [FIG8, CIRCLE], ids=["figure8", "circle"])
def test_ramp_in_starts_at_rest(ref):
    tr = traj(ref)
    out = full(tr, 0.0)
    np.testing.assert_allclose(out[3:9], 0.0, atol=1e-15)
    # jerk is zero at the start as well: velocity grows like t^3
    v_small = np.linalg.norm(full(tr, 1e-3)[3:6])
    assert v_small < 1e-6
    # before t = 0 the reference holds its start
    np.testing.assert_allclose(full(tr, -1.0), out)


def test_figure8_geometry_and_speed():
    ref = Figure8Reference(center_ned_m=(0.0, 0.0, -2.0), amplitude_m=2.0, period_s=12.0, ramp_s=6.0)
    tr = traj(ref)
    omega = 2 * math.pi / 12.0
    np.testing.assert_allclose(tr.at(0.0)[0], [0.0, 0.0, -2.0])
    rows = tr.sample(np.linspace(6.0, 18.0, 4001))
    assert abs(rows[:, 0].max() - 2.0) < 1e-6 and abs(rows[:, 0].min() + 2.0) < 1e-6
    assert abs(rows[:, 1].max() - 1.0) < 1e-6 and abs(rows[:, 1].min() + 1.0) < 1e-6
    np.testing.assert_allclose(rows[:, 2], -2.0)
    np.testing.assert_allclose(rows[:, 5], 0.0)
    # after the ramp the phase is omega (t - ramp/2): at t = 3 + k * 6 s the path crosses the centre
    p, v, _, _ = tr.at(9.0)
    np.testing.assert_allclose(p, [0.0, 0.0, -2.0], atol=1e-12)
    assert abs(np.linalg.norm(v) - 2.0 * omega * math.sqrt(2.0)) < 1e-12
    # periodic after the ramp
    np.testing.assert_allclose(full(tr, 7.3), full(tr, 19.3), atol=1e-9)


def test_figure8_heading_rotates_long_axis():
    ref = Figure8Reference(center_ned_m=(0.0, 0.0, -2.0), amplitude_m=2.0, period_s=12.0,
                           ramp_s=0.0, heading_deg=90.0)
    tr = traj(ref)
    p, _, _, _ = tr.at(3.0)  # phase pi/2: the tip of the long axis
    np.testing.assert_allclose(p, [0.0, 2.0, -2.0], atol=1e-12)


def test_circle_geometry_direction_and_speed():
    ref = CircleReference(center_ned_m=(1.0, 2.0, -2.0), radius_m=1.5, period_s=10.0, ramp_s=5.0,
                          start_angle_deg=0.0, clockwise=True)
    tr = traj(ref)
    np.testing.assert_allclose(tr.at(0.0)[0], [2.5, 2.0, -2.0], atol=1e-12)
    omega = 2 * math.pi / 10.0
    for t in np.linspace(5.0, 30.0, 101):
        p, v, a, _ = tr.at(t)
        assert abs(np.linalg.norm(p[:2] - [1.0, 2.0]) - 1.5) < 1e-12
        assert abs(np.linalg.norm(v) - 1.5 * omega) < 1e-12
        assert abs(np.linalg.norm(a) - 1.5 * omega**2) < 1e-12
        np.testing.assert_allclose(a[:2], -omega**2 * (p[:2] - [1.0, 2.0]), atol=1e-12)
    # clockwise seen from above: from North of the centre it heads East
    assert tr.at(1.0)[1][1] > 0.0
    ccw = traj(CircleReference(center_ned_m=(1.0, 2.0, -2.0), radius_m=1.5, period_s=10.0,
                               ramp_s=5.0, clockwise=False))
    assert ccw.at(1.0)[1][1] < 0.0


def test_hover_and_step():
    tr = traj(HoverReference(position_ned_m=(1.0, 2.0, -3.0), yaw_deg=200.0))
    p, v, a, yaw = tr.at(7.0)
    np.testing.assert_allclose(p, [1, 2, -3])
    np.testing.assert_allclose(np.r_[v, a], 0.0)
    assert abs(yaw - math.radians(200.0 - 360.0)) < 1e-12
    st = traj(StepReference(position_ned_m=(0.0, 0.0, -2.0), step_ned_m=(1.0, 0.0, 0.5), step_t_s=2.0))
    np.testing.assert_allclose(st.at(1.9999)[0], [0, 0, -2])
    np.testing.assert_allclose(st.at(2.0)[0], [1, 0, -1.5])
    for t in (0.0, 1.0, 2.0, 5.0):
        np.testing.assert_allclose(np.r_[st.at(t)[1], st.at(t)[2]], 0.0)  # no feed-forward


def test_takeoff_climb():
    ground = InitialConfig(position_ned_m=(0.5, -0.5, 0.0), yaw_deg=10.0, on_ground=True)
    ref = HoverReference(position_ned_m=(0.0, 0.0, -2.0), yaw_deg=-20.0, takeoff_s=5.0)
    tr = traj(ref, ground)
    assert tr.takeoff_s == 5.0
    p, v, a, yaw = tr.at(0.0)
    np.testing.assert_allclose(p, [0.5, -0.5, 0.0])
    np.testing.assert_allclose(np.r_[v, a], 0.0)
    assert abs(yaw - math.radians(10.0)) < 1e-12
    p, v, a, yaw = tr.at(2.5)
    np.testing.assert_allclose(p, [0.25, -0.25, -1.0], atol=1e-12)
    assert v[2] < 0.0  # climbing = negative Down velocity
    for t in (5.0 - 1e-9, 5.0, 6.0):
        p, v, a, yaw = tr.at(t)
        np.testing.assert_allclose(p, [0, 0, -2], atol=1e-7)
        np.testing.assert_allclose(np.r_[v, a], 0.0, atol=1e-6)
        assert abs(yaw - math.radians(-20.0)) < 1e-7
    # without on_ground, takeoff_s is ignored
    assert traj(ref, HOVER_START).takeoff_s == 0.0


def test_takeoff_delays_the_reference_proper():
    ground = InitialConfig(position_ned_m=(0.0, 0.0, 0.0), on_ground=True)
    ref = Figure8Reference(center_ned_m=(0.0, 0.0, -2.0), amplitude_m=2.0, period_s=12.0,
                           ramp_s=6.0, takeoff_s=4.0)
    with_to, without = traj(ref, ground), traj(ref, HOVER_START)
    for t in (0.0, 3.0, 7.5, 20.0):
        np.testing.assert_allclose(full(with_to, t + 4.0), full(without, t), atol=1e-12)
    np.testing.assert_allclose(with_to.at(4.0)[0], [0, 0, -2], atol=1e-12)


def test_out_without_yaw_rate_slot():
    kind, prm = trajectory_params(WPS, HOVER_START)
    short = np.zeros(10)
    long = np.zeros(REF_SIZE)
    reference_at(kind, prm, 5.0, short)
    reference_at(kind, prm, 5.0, long)
    np.testing.assert_array_equal(short, long[:10])


def test_packing_layout():
    kind, prm = trajectory_params(WPS, HOVER_START)
    assert kind == KIND_CODES["waypoints"]
    assert prm.dtype == np.float64 and prm.flags.c_contiguous
    assert prm[0] == 0.0 and int(prm[HDR]) == len(WPS.waypoints)
    with pytest.raises(ValueError):
        Trajectory(99, prm)


def test_bundled_waypoints_square():
    s = load_scenario(SCENARIOS / "waypoints.toml")
    tr = s.trajectory()
    corners = [(0, 0), (2, 0), (2, 2), (0, 2), (0, 0)]
    for wp, c in zip(s.reference.waypoints, corners):
        np.testing.assert_allclose(tr.at(wp.time_s)[0], [c[0], c[1], -2.0], atol=1e-12)
    speeds = np.linalg.norm(tr.sample(np.linspace(0, 24, 2401))[:, 3:6], axis=1)
    assert abs(speeds.max() - 1.875 * 2.0 / 4.0) < 1e-3


@pytest.mark.parametrize("case", list(CASES) + ["hover", "step"])
def test_compiled_matches_interpreted(case):
    if case == "hover":
        ref, initial, t_end = HoverReference(position_ned_m=(1.0, 0.0, -2.0), yaw_deg=33.0), HOVER_START, 5.0
    elif case == "step":
        ref, initial, t_end = StepReference(position_ned_m=(0.0, 0.0, -2.0), step_ned_m=(1.0, 0.0, 0.0),
                                            step_t_s=2.0), HOVER_START, 5.0
    else:
        ref, initial, t_end = CASES[case]
    kind, prm = trajectory_params(ref, initial)
    a, b = np.zeros(REF_SIZE), np.zeros(REF_SIZE)
    for t in np.linspace(-1.0, t_end + 5.0, 997):
        reference_at(kind, prm, float(t), a)
        reference_at.py_func(kind, prm, float(t), b)
        np.testing.assert_allclose(a, b, rtol=0.0, atol=1e-9)
