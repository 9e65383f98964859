"""PX4's multicopter rate controller and control allocation, for body-rate + thrust setpoints.

What PX4 runs when a companion streams ``SET_ATTITUDE_TARGET`` with the
attitude ignored (OFFBOARD, ``offboard_control_mode.body_rate``): the rate loop
of ``src/lib/rate_control/rate_control.cpp`` and the sequential-desaturation
allocator of ``src/modules/control_allocator`` (airmode off). Here:

    rate PID    tau = K (P e + I_int - D dw/dt),  e = w_sp - w      (normalised torque, FF = 0)
    integral    I_int += i_f I e dt,  i_f = max(0, 1 - (e / 400 deg/s)^2),  |I_int| <= *_INT_LIM,
                not while landed
    D term      on the measured angular acceleration, low-passed at 30 Hz (PX4 IMU_DGYRO_CUTOFF)
    allocation  u = mix [tau; T] (normalised rotor thrust 0..1), mix = pinv of the rotor effectiveness
                normalised as PX4 does (roll and pitch by the larger column RMS over n/2 rotors, yaw by
                its largest entry, thrust by its mean), then PX4's desaturation: thrust reduced only,
                roll and pitch reduced, yaw added last with 15 % headroom (MINIMUM_YAW_MARGIN)
    output      motor command c from u by the vehicle's thrust curve (PX4 THR_MDL_FAC):
                u = f c^2 + (1 - f) c

Gains are the SITL parameters ``MC_ROLLRATE_P/I/D/K``, ``MC_PITCHRATE_*``,
``MC_YAWRATE_*`` and ``MC_RR/PR/YR_INT_LIM`` with PX4's defaults
(``src/modules/mc_rate_control/mc_rate_control_params.c``: P 0.15/0.15/0.2,
I 0.2/0.2/0.1, D 0.003/0.003/0, K 1, integrator limit 0.3), which PX4 also
flies its SIH quad-X with (airframe 10040 sets none). Not modelled: the
allocator's saturation feedback to the integrator, the D-term notch filters,
thrust and torque feed-forward, battery scaling.
"""

from __future__ import annotations

import math

import numpy as np

from pmrac_mav.core.allocation import MINIMUM_YAW_MARGIN
from pmrac_mav.model.effectiveness import moment_map, thrust_to_command

RATE_LOOP_HZ = 400.0
"""Rate-loop frequency (PX4 ``IMU_GYRO_RATEMAX`` default)."""
DGYRO_CUTOFF_HZ = 30.0
"""Low-pass cut-off of the angular acceleration in the D term (PX4 ``IMU_DGYRO_CUTOFF`` default)."""
I_FACTOR_RATE_RAD_S = math.radians(400.0)
"""The integral gain fades with the rate error over this (PX4 rate_control.cpp)."""
RATE_MAX_RAD_S = (math.radians(220.0), math.radians(220.0), math.radians(200.0))
"""Rate setpoints are limited to PX4's MC_ROLLRATE_MAX / MC_PITCHRATE_MAX / MC_YAWRATE_MAX defaults."""

AXES = (("ROLLRATE", "RR"), ("PITCHRATE", "PR"), ("YAWRATE", "YR"))


def normalised_mix(vehicle) -> np.ndarray:
    """PX4's normalised allocation matrix (n x 4: roll, pitch, yaw torque, collective thrust ->
    normalised rotor thrust) for the vehicle's rotor geometry."""
    W = moment_map(vehicle)                      # torque per N of rotor thrust (3 x n)
    n = W.shape[1]
    E = np.vstack([W, np.ones((1, n))])          # [torque; thrust] per unit normalised thrust (scale free)
    mix = np.linalg.pinv(E)
    roll = math.sqrt(float(mix[:, 0] @ mix[:, 0]) / (n / 2.0))
    pitch = math.sqrt(float(mix[:, 1] @ mix[:, 1]) / (n / 2.0))
    scale = np.array([max(roll, pitch), max(roll, pitch), float(np.max(mix[:, 2])),
                      float(np.sum(np.abs(mix[:, 3]))) / n])
    return mix / scale


def _desaturation_gain(d: np.ndarray, u: np.ndarray, lo: float, hi: np.ndarray) -> float:
    k_min = k_max = 0.0
    for i in range(u.size):
        if abs(d[i]) < 1e-7:
            continue
        for bound, out in ((lo, u[i] < lo), (hi[i], u[i] > hi[i])):
            if out:
                k = (bound - u[i]) / d[i]
                k_min, k_max = min(k_min, k), max(k_max, k)
    return k_min + k_max


def _desaturate(u: np.ndarray, d: np.ndarray, hi: np.ndarray, increase_only: bool = False) -> None:
    gain = _desaturation_gain(d, u, 0.0, hi)
    if increase_only and gain < 0.0:
        return
    u += gain * d
    u += 0.5 * _desaturation_gain(d, u, 0.0, hi) * d


def allocate(mix: np.ndarray, torque, thrust: float) -> np.ndarray:
    """Normalised rotor thrusts (0..1) for normalised ``torque`` (3,) and collective ``thrust``, with
    PX4's sequential desaturation (airmode off)."""
    n = mix.shape[0]
    hi = np.ones(n)
    u = mix[:, 0] * torque[0] + mix[:, 1] * torque[1] + mix[:, 3] * thrust
    _desaturate(u, -mix[:, 3], hi, increase_only=True)   # only less thrust
    _desaturate(u, mix[:, 0].copy(), hi)
    _desaturate(u, mix[:, 1].copy(), hi)
    u += mix[:, 2] * torque[2]
    hi_yaw = hi + MINIMUM_YAW_MARGIN
    _desaturate(u, mix[:, 2].copy(), hi_yaw)
    _desaturate(u, -mix[:, 3], hi, increase_only=True)
    return np.clip(u, 0.0, 1.0)


class RateController:
    """Body-rate setpoints -> motor commands, as PX4 (module docstring). ``params`` is the SITL's
    parameter table (gains read at every step, so PARAM_SET tunes in flight)."""

    def __init__(self, vehicle, params):
        self.vehicle = vehicle
        self.params = params
        self.mix = normalised_mix(vehicle)
        self.rates_sp = np.zeros(3)
        self.thrust_sp = 0.0
        self.reset()

    def reset(self) -> None:
        self.integral = np.zeros(3)
        self._last_rate: np.ndarray | None = None
        self._accel = np.zeros(3)
        self._last_t: float | None = None

    def set_setpoint(self, rates_frd, thrust: float) -> None:
        r = np.asarray(rates_frd, dtype=float)
        self.rates_sp = np.clip(r, -np.array(RATE_MAX_RAD_S), np.array(RATE_MAX_RAD_S))
        self.thrust_sp = min(max(float(thrust), 0.0), 1.0)

    def gains(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        p = self.params
        k = np.array([p[f"MC_{a}_K"] for a, _ in AXES])
        return (k * np.array([p[f"MC_{a}_P"] for a, _ in AXES]), k * np.array([p[f"MC_{a}_I"] for a, _ in AXES]),
                k * np.array([p[f"MC_{a}_D"] for a, _ in AXES]), np.array([p[f"MC_{s}_INT_LIM"] for _, s in AXES]))

    def step(self, t: float, rate_frd, landed: bool) -> np.ndarray:
        """Motor commands (0..1, (n,)) for the measured body rates at time ``t``."""
        w = np.asarray(rate_frd, dtype=float)
        dt = 1.0 / RATE_LOOP_HZ if self._last_t is None else min(max(t - self._last_t, 1e-4), 0.05)
        self._last_t = t
        if self._last_rate is not None:
            alpha = 1.0 - math.exp(-2.0 * math.pi * DGYRO_CUTOFF_HZ * dt)
            self._accel += alpha * ((w - self._last_rate) / dt - self._accel)
        self._last_rate = w
        kp, ki, kd, lim = self.gains()
        e = self.rates_sp - w
        torque = kp * e + self.integral - kd * self._accel
        if not landed:
            i_f = np.maximum(0.0, 1.0 - (e / I_FACTOR_RATE_RAD_S) ** 2)
            self.integral = np.clip(self.integral + i_f * ki * e * dt, -lim, lim)
        u = allocate(self.mix, torque, self.thrust_sp)
        v = self.vehicle
        return thrust_to_command(u * v.thrust_max_n, v.thrust_max_n, v.thrust_curve_factor)
