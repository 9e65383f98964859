"""Body rates + thrust (SET_ATTITUDE_TARGET, attitude ignored): PX4's rate loop and allocation in the SITL."""

from __future__ import annotations

import math

import numpy as np

from pmrac_mav.link.transport import mavlink as M

from sitl.rate_control import allocate, normalised_mix
from pmrac_mav.core.constants import G
from test_mavlink_sitl import Gcs, make_sitl

HOVER_U = G / 20.0   # the SIH quad: 1 kg, 4 x 5 N


def rates_target(rates, thrust, time_boot_ms=0, mask=M.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE):
    return M.MAVLink_set_attitude_target_message(time_boot_ms, 1, 1, mask, [1.0, 0.0, 0.0, 0.0], *rates, thrust)


def stream(gcs, rates, thrust, sim_s, rate_hz=100.0):
    dt = 1.0 / rate_hz
    t_end = gcs.v.t_s + sim_s
    while gcs.v.t_s < t_end:
        gcs.send(rates_target(rates, thrust))
        gcs.run(dt, dt=dt / 2)


def test_normalised_mix_is_px4s_for_a_quad_x(vehicle_cfg):
    mix = normalised_mix(vehicle_cfg)
    np.testing.assert_allclose(mix[:, 3], 1.0)                       # thrust: every rotor
    np.testing.assert_allclose(np.abs(mix[:, 0:2]), 1 / math.sqrt(2))  # roll, pitch: RMS over n/2 rotors
    np.testing.assert_allclose(np.abs(mix[:, 2]), 1.0)                # yaw: by its largest entry
    from pmrac_mav.model.effectiveness import moment_map
    np.testing.assert_array_equal(np.sign(mix[:, 0:3]), np.sign(moment_map(vehicle_cfg).T))  # same signs as the geometry


def test_allocation_desaturates_like_px4(vehicle_cfg):
    mix = normalised_mix(vehicle_cfg)
    u = allocate(mix, [0.0, 0.0, 0.0], 0.5)
    np.testing.assert_allclose(u, 0.5)
    u = allocate(mix, [0.5, 0.0, 0.0], 0.9)       # roll at high thrust: thrust gives way, roll kept
    assert u.max() <= 1.0 + 1e-9 and u.min() >= -1e-9
    np.testing.assert_allclose(u.max() - u.min(), 2 * 0.5 / math.sqrt(2))
    assert u.mean() < 0.9
    u = allocate(mix, [1.0, 0.0, 0.0], 0.5)       # more roll than the rotors can give: roll reduced to fit
    np.testing.assert_allclose([u.max(), u.min()], [1.0, 0.0], atol=1e-9)
    u = allocate(mix, [0.0, 0.0, 1.0], 1.0)       # yaw at full thrust: some yaw response (15 % headroom)
    assert u.max() - u.min() > 0.1 and u.max() <= 1.0


def test_offboard_with_a_rates_stream_flies_px4s_rate_loop(vehicle_cfg):
    gcs = Gcs(make_sitl(vehicle_cfg))
    v = gcs.v
    assert gcs.command(M.MAV_CMD_DO_SET_MODE, 1, 6, 0).result == M.MAV_RESULT_DENIED   # no stream yet
    stream(gcs, (0.0, 0.0, 0.0), 0.0, 1.0)
    assert gcs.command(M.MAV_CMD_DO_SET_MODE, 1, 6, 0).result == M.MAV_RESULT_ACCEPTED
    assert gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1.0).result == M.MAV_RESULT_ACCEPTED
    stream(gcs, (0.0, 0.0, 0.0), HOVER_U + 0.1, 1.5)          # climb level
    x = v.plant.truth()
    assert x.pos_ned_m[2] < -0.3 and v.mode_name == "OFFBOARD"
    tilt = math.degrees(math.acos(max(-1.0, min(1.0, 1 - 2 * (x.q_wxyz[1] ** 2 + x.q_wxyz[2] ** 2)))))
    assert tilt < 3.0 and np.all(np.abs(x.omega_frd_rad_s) < 0.1)
    assert v.stats["sp_applied"] > 100
    # a roll-rate step: PX4's gains track it within a tenth of a second
    stream(gcs, (0.5, 0.0, 0.0), HOVER_U, 0.15)
    p = v.plant.truth().omega_frd_rad_s
    assert abs(p[0] - 0.5) < 0.15 and abs(p[1]) < 0.1 and abs(p[2]) < 0.1
    stream(gcs, (0.0, 0.0, 0.0), HOVER_U, 0.3)
    assert abs(v.plant.truth().omega_frd_rad_s[0]) < 0.1
    # the gains are parameters: P = 0 on roll (PX4 bounds: >= 0.01) is refused
    assert not v.params.set("MC_ROLLRATE_P", 0.0) and v.params["MC_ROLLRATE_P"] == 0.15


def test_attitude_targets_and_non_finite_rates_are_not_flown(vehicle_cfg):
    gcs = Gcs(make_sitl(vehicle_cfg))
    v = gcs.v
    gcs.send(rates_target((0.0, 0.0, 0.0), 0.5, mask=0))                # attitude not ignored
    gcs.send(rates_target((math.nan, 0.0, 0.0), 0.5))
    gcs.send(rates_target((0.0, 0.0, 0.0), math.inf))
    gcs.run(0.05)
    assert v.stats["sp_attitude_unsupported"] == 1 and v.stats["sp_rejected"] == 2
    assert v.commander.last_sp_t is None   # none of them counts as a setpoint stream
