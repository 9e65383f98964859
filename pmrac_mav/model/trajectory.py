"""Reference trajectories: position, velocity, acceleration feed-forward and yaw.

The reference of a scenario (``[reference]`` in its TOML file, see
:mod:`pmrac_mav.config.scenario`) is packed once by :func:`trajectory_params`
into an integer kind code and a flat ``float64`` parameter vector; the
compiled kernel :func:`reference_at` then evaluates it at any time with scalar
math only (no allocation), so it can run inside the 1 kHz loop.

Output layout of :func:`reference_at` (``out`` needs at least 10 entries)::

    out[0:3]  position NED (m)
    out[3:6]  velocity NED (m/s)
    out[6:9]  acceleration NED (m/s^2), the feed-forward
    out[9]    yaw (rad), wrapped to [-pi, pi)
    out[10]   yaw rate (rad/s), written only if len(out) > 10

Kinds (all start at rest, so a reference never begins with a velocity jump
unless the file asks for a step):

- ``hover``: a constant point and yaw.
- ``step``: a constant point until ``step_t_s``, then the point plus
  ``step_ned_m``; no feed-forward (velocity and acceleration are zero).
- ``waypoints``: minimum-jerk (quintic) segments between consecutive
  waypoints, zero velocity and acceleration at every waypoint; holds the first
  waypoint before its time and the last one after its time. Yaw is
  interpolated the same way along the shorter arc.
- ``figure8``: lemniscate of Gerono in the horizontal plane,
  ``x = A sin(phi)``, ``y = (A/2) sin(2 phi)`` along/across the axis
  ``heading`` (0 = long axis along North), at constant Down; starts at the
  centre.
- ``circle``: ``center + r (cos theta, sin theta, 0)`` with
  ``theta = start_angle + dir * phi`` (dir = +1 clockwise seen from above,
  i.e. North towards East); starts on the circle at bearing ``start_angle``.

For ``figure8`` and ``circle`` the phase follows a smooth start: its rate is
``omega * sigma(t / ramp_s)`` with the minimum-jerk blend
``sigma(u) = 10u^3 - 15u^4 + 6u^5``, so velocity, acceleration and jerk of
the reference are all zero at ``t = 0`` and the phase rate reaches ``omega``
with zero phase acceleration at ``t = ramp_s``.

Take-off: if the vehicle starts on the ground, the header of ``prm`` holds a
climb of ``takeoff_s`` seconds (minimum-jerk, position and yaw) from the
initial position to the reference's starting point, and the reference proper
is delayed by ``takeoff_s`` (its times count from the end of the climb).
"""

from __future__ import annotations

import math

import numpy as np

from ..core.layout import REF_SIZE  # noqa: F401  (the reference layout is the controller's)
from ..jit import kernel

# --- kind codes -------------------------------------------------------------
KIND_HOVER = 0
KIND_STEP = 1
KIND_WAYPOINTS = 2
KIND_FIGURE8 = 3
KIND_CIRCLE = 4
KIND_CODES = {
    "hover": KIND_HOVER,
    "step": KIND_STEP,
    "waypoints": KIND_WAYPOINTS,
    "figure8": KIND_FIGURE8,
    "circle": KIND_CIRCLE,
}
KIND_NAMES = {v: k for k, v in KIND_CODES.items()}

# REF_SIZE: length of an ``out`` vector that also receives the yaw rate (layout: core.layout.REF_*)

# --- parameter vector layout ------------------------------------------------
# header: [0] takeoff duration T0 (0 = none), [1:4] takeoff start position,
# [4] takeoff start yaw, [5:8] takeoff end position, [8] takeoff end yaw,
# [9:12] reserved.  Kind-specific parameters start at HDR.
HDR = 12
WP_STRIDE = 5  # per waypoint: time, N, E, D, yaw (unwrapped)

_TWO_PI = 2.0 * math.pi


@kernel
def _quintic(u):
    """Minimum-jerk blend sigma(u) on [0, 1] and its first two u-derivatives."""
    if u <= 0.0:
        return 0.0, 0.0, 0.0
    if u >= 1.0:
        return 1.0, 0.0, 0.0
    u2 = u * u
    u3 = u2 * u
    s = u3 * (10.0 - 15.0 * u + 6.0 * u2)
    ds = u2 * (30.0 - 60.0 * u + 30.0 * u2)
    dds = u * (60.0 - 180.0 * u + 120.0 * u2)
    return s, ds, dds


@kernel
def _smooth_phase(t, omega, ramp_s):
    """Phase, phase rate and phase acceleration with a minimum-jerk start.

    phi_dot = omega * sigma(t / ramp_s) while t < ramp_s, then omega;
    phi = omega * ramp_s * S(u) with S(u) = 2.5u^4 - 3u^5 + u^6 (S(1) = 1/2),
    so phi = omega * (t - ramp_s / 2) after the ramp.
    """
    if ramp_s <= 0.0:
        return omega * t, omega, 0.0
    if t >= ramp_s:
        return omega * (t - 0.5 * ramp_s), omega, 0.0
    u = t / ramp_s
    u2 = u * u
    u3 = u2 * u
    phi = omega * ramp_s * u2 * u2 * (2.5 - 3.0 * u + u2)
    dphi = omega * u3 * (10.0 - 15.0 * u + 6.0 * u2)
    ddphi = omega / ramp_s * u2 * (30.0 - 60.0 * u + 30.0 * u2)
    return phi, dphi, ddphi


@kernel
def _wrap_pi(a):
    """Angle wrapped to [-pi, pi)."""
    return a - _TWO_PI * math.floor((a + math.pi) / _TWO_PI)


@kernel
def reference_at(kind, prm, t, out):
    """Evaluate the packed reference ``(kind, prm)`` at time ``t`` (s) into ``out``.

    Times before 0 evaluate as ``t = 0``. See the module docstring for the
    layout of ``out``; ``prm`` comes from :func:`trajectory_params`.
    """
    for i in range(10):
        out[i] = 0.0
    if t < 0.0:
        t = 0.0
    yaw = 0.0
    yaw_rate = 0.0
    t0 = prm[0]
    if t < t0:
        # take-off climb: minimum-jerk from the ground to the reference start
        s, ds, dds = _quintic(t / t0)
        for i in range(3):
            d = prm[5 + i] - prm[1 + i]
            out[i] = prm[1 + i] + d * s
            out[3 + i] = d * ds / t0
            out[6 + i] = d * dds / (t0 * t0)
        dy = prm[8] - prm[4]
        yaw = prm[4] + dy * s
        yaw_rate = dy * ds / t0
    else:
        tr = t - t0
        h = HDR
        if kind == KIND_HOVER:
            out[0] = prm[h]
            out[1] = prm[h + 1]
            out[2] = prm[h + 2]
            yaw = prm[h + 3]
        elif kind == KIND_STEP:
            on = 1.0 if tr >= prm[h + 6] else 0.0
            out[0] = prm[h] + on * prm[h + 3]
            out[1] = prm[h + 1] + on * prm[h + 4]
            out[2] = prm[h + 2] + on * prm[h + 5]
            yaw = prm[h + 7]
        elif kind == KIND_WAYPOINTS:
            n = int(prm[h])
            b = h + 1
            last = b + (n - 1) * WP_STRIDE
            if n == 1 or tr <= prm[b]:
                k0 = b
                k1 = -1
            elif tr >= prm[last]:
                k0 = last
                k1 = -1
            else:
                # binary search: waypoint index lo with t_lo <= tr < t_{lo+1}
                lo = 0
                hi = n - 1
                while hi - lo > 1:
                    mid = (lo + hi) // 2
                    if prm[b + mid * WP_STRIDE] <= tr:
                        lo = mid
                    else:
                        hi = mid
                k0 = b + lo * WP_STRIDE
                k1 = k0 + WP_STRIDE
            if k1 < 0:
                out[0] = prm[k0 + 1]
                out[1] = prm[k0 + 2]
                out[2] = prm[k0 + 3]
                yaw = prm[k0 + 4]
            else:
                dt = prm[k1] - prm[k0]
                s, ds, dds = _quintic((tr - prm[k0]) / dt)
                for i in range(3):
                    d = prm[k1 + 1 + i] - prm[k0 + 1 + i]
                    out[i] = prm[k0 + 1 + i] + d * s
                    out[3 + i] = d * ds / dt
                    out[6 + i] = d * dds / (dt * dt)
                dy = prm[k1 + 4] - prm[k0 + 4]
                yaw = prm[k0 + 4] + dy * s
                yaw_rate = dy * ds / dt
        elif kind == KIND_FIGURE8:
            amp = prm[h + 3]
            phi, dphi, ddphi = _smooth_phase(tr, prm[h + 4], prm[h + 5])
            ch = math.cos(prm[h + 6])
            sh = math.sin(prm[h + 6])
            sp = math.sin(phi)
            cp = math.cos(phi)
            s2 = math.sin(2.0 * phi)
            c2 = math.cos(2.0 * phi)
            # local frame: x along the long axis, y across it
            x = amp * sp
            y = 0.5 * amp * s2
            x1 = amp * cp           # dx/dphi
            y1 = amp * c2
            x2 = -amp * sp          # d2x/dphi2
            y2 = -2.0 * amp * s2
            vx = x1 * dphi
            vy = y1 * dphi
            ax = x2 * dphi * dphi + x1 * ddphi
            ay = y2 * dphi * dphi + y1 * ddphi
            out[0] = prm[h] + ch * x - sh * y
            out[1] = prm[h + 1] + sh * x + ch * y
            out[2] = prm[h + 2]
            out[3] = ch * vx - sh * vy
            out[4] = sh * vx + ch * vy
            out[6] = ch * ax - sh * ay
            out[7] = sh * ax + ch * ay
            yaw = prm[h + 7]
        elif kind == KIND_CIRCLE:
            r = prm[h + 3]
            phi, dphi, ddphi = _smooth_phase(tr, prm[h + 4], prm[h + 5])
            sgn = prm[h + 8]
            th = prm[h + 6] + sgn * phi
            dth = sgn * dphi
            ddth = sgn * ddphi
            c = math.cos(th)
            s = math.sin(th)
            out[0] = prm[h] + r * c
            out[1] = prm[h + 1] + r * s
            out[2] = prm[h + 2]
            out[3] = -r * s * dth
            out[4] = r * c * dth
            out[6] = -r * c * dth * dth - r * s * ddth
            out[7] = -r * s * dth * dth + r * c * ddth
            yaw = prm[h + 7]
        else:
            raise ValueError("reference_at: unknown trajectory kind")
    out[9] = _wrap_pi(yaw)
    if out.shape[0] > 10:
        out[10] = yaw_rate


def _wrap(a: float) -> float:
    return a - _TWO_PI * math.floor((a + math.pi) / _TWO_PI)


def _vec3(x) -> list[float]:
    return [float(x[0]), float(x[1]), float(x[2])]


def trajectory_params(reference_cfg, initial_cfg=None) -> tuple[int, np.ndarray]:
    """Pack a reference config (and the initial state, for take-off) for :func:`reference_at`.

    ``reference_cfg`` is one of the reference classes of
    :mod:`pmrac_mav.config.scenario` (its ``kind`` attribute selects the
    layout); ``initial_cfg`` an ``InitialConfig`` or None. If
    ``initial_cfg.on_ground`` is true and ``reference_cfg.takeoff_s > 0`` the
    take-off climb is packed into the header. Returns ``(kind_code, prm)``
    with ``prm`` a C-contiguous float64 vector.
    """
    kind_name = reference_cfg.kind
    if kind_name not in KIND_CODES:
        raise ValueError(f"unknown reference kind {kind_name!r}")
    kind = KIND_CODES[kind_name]
    body: list[float]
    rc = reference_cfg
    if kind == KIND_HOVER:
        body = _vec3(rc.position_ned_m) + [math.radians(rc.yaw_deg)]
    elif kind == KIND_STEP:
        body = (_vec3(rc.position_ned_m) + _vec3(rc.step_ned_m)
                + [float(rc.step_t_s), math.radians(rc.yaw_deg)])
    elif kind == KIND_WAYPOINTS:
        wps = rc.waypoints
        body = [float(len(wps))]
        yaw_prev = None
        for wp in wps:
            yaw = math.radians(wp.yaw_deg)
            if yaw_prev is not None:  # unwrap: turn the shorter way
                yaw = yaw_prev + _wrap(yaw - yaw_prev)
            yaw_prev = yaw
            body += [float(wp.time_s)] + _vec3(wp.position_ned_m) + [yaw]
    elif kind == KIND_FIGURE8:
        body = _vec3(rc.center_ned_m) + [
            float(rc.amplitude_m), _TWO_PI / rc.period_s, float(rc.ramp_s),
            math.radians(rc.heading_deg), math.radians(rc.yaw_deg),
        ]
    else:  # circle
        body = _vec3(rc.center_ned_m) + [
            float(rc.radius_m), _TWO_PI / rc.period_s, float(rc.ramp_s),
            math.radians(rc.start_angle_deg), math.radians(rc.yaw_deg),
            1.0 if rc.clockwise else -1.0,
        ]
    prm = np.zeros(HDR + len(body), dtype=np.float64)
    prm[HDR:] = body
    takeoff_s = float(getattr(rc, "takeoff_s", 0.0))
    if initial_cfg is not None and initial_cfg.on_ground and takeoff_s > 0.0:
        start = np.zeros(REF_SIZE)
        reference_at(kind, prm, 0.0, start)  # the reference proper at its t = 0
        yaw0 = math.radians(initial_cfg.yaw_deg)
        prm[0] = takeoff_s
        prm[1:4] = _vec3(initial_cfg.position_ned_m)
        prm[4] = yaw0
        prm[5:8] = start[0:3]
        prm[8] = yaw0 + _wrap(start[9] - yaw0)
    return kind, np.ascontiguousarray(prm)


class Trajectory:
    """Python convenience wrapper around :func:`reference_at` (not for the hot loop)."""

    def __init__(self, kind: int, prm: np.ndarray):
        if kind not in KIND_NAMES:
            raise ValueError(f"unknown trajectory kind code {kind}")
        self.kind = int(kind)
        self.prm = np.ascontiguousarray(prm, dtype=np.float64)
        self._out = np.zeros(REF_SIZE)

    @classmethod
    def from_config(cls, reference_cfg, initial_cfg=None) -> "Trajectory":
        return cls(*trajectory_params(reference_cfg, initial_cfg))

    @classmethod
    def from_scenario(cls, scenario) -> "Trajectory":
        return cls.from_config(scenario.reference, scenario.initial)

    @property
    def kind_name(self) -> str:
        return KIND_NAMES[self.kind]

    @property
    def takeoff_s(self) -> float:
        """Duration of the packed take-off climb (0 if none)."""
        return float(self.prm[0])

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """(position NED m, velocity NED m/s, acceleration NED m/s^2, yaw rad) at ``t``."""
        o = self._out
        reference_at(self.kind, self.prm, float(t), o)
        return o[0:3].copy(), o[3:6].copy(), o[6:9].copy(), float(o[9])

    def yaw_rate(self, t: float) -> float:
        reference_at(self.kind, self.prm, float(t), self._out)
        return float(self._out[10])

    def sample(self, times) -> np.ndarray:
        """Rows ``out`` (length :data:`REF_SIZE`) for each time in ``times``."""
        times = np.asarray(times, dtype=float)
        res = np.zeros((times.size, REF_SIZE))
        for k, t in enumerate(times.ravel()):
            reference_at(self.kind, self.prm, float(t), res[k])
        return res
