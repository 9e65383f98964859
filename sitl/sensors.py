"""Sensor outputs of the SITL, DESIGN §3: what an EKF would hand the controller.

Four channels (:data:`CHANNELS`), each with white noise (1-sigma), a constant
bias, an output rate and a transport delay from
:class:`pmrac_mav.config.sensors.SensorsConfig`:

- ``position`` NED (m) and ``velocity`` NED (m/s): additive noise + bias;
- ``attitude``: a small rotation applied in the body frame,
  ``q_meas = q ⊗ exp(bias) ⊗ exp(noise)`` with rotation vectors (rad); the
  bias is a fixed small rotation; the result is a unit quaternion;
- ``rates`` FRD (rad/s): additive noise + bias.  The accelerometer specific
  force travels with the rates channel (same rate and delay, the IMU) and
  carries no noise (SensorsConfig has no accelerometer channel).

All randomness is counter-based (:mod:`sitl.noise`): the noise of sample k of
channel c is ``sigma_c * normal(key, k, c)``, with the key (two 32-bit words)
drawn once from the seeded ``numpy.random.Generator`` passed in.  It is
computed inside the compiled kernels when a sample is taken — nothing is
pre-drawn, nothing is allocated — and it depends on (seed, channel, sample
index) alone, not on how often or in what order the outputs are read: the
in-process runner and the SITL faces give the same measurement for the same
sample.  White noise per axis (std ``noise``), a constant ``bias`` (no random
walk).  ``enabled = false`` gives the exact truth: no noise, no bias, no rate
hold and no delay.

Rate and delay (:meth:`SensorModel.latest`): channel c samples the truth at
the instants ``t_k = k / rate_c`` and each sample becomes visible
``delay_c`` later; between samples the output holds (zero-order hold).  The
true states come from a ring buffer (``hist_t``, ``hist_x``, ``hist_head``)
that the plant fills every physics step, sized by the largest
``delay + period``.

Layouts: noise / bias vectors (``NOISE_SIZE = 12``) ``[N_POS:+3, N_VEL:+3,
N_ATT:+3 (rotation vector), N_RATES:+3]``; measurement vectors
(``MEAS_SIZE = 13``) ``[M_POS:+3, M_VEL:+3, M_Q:+4, M_OMEGA:+3]`` — the same
order as the first 13 entries of the plant state; history rows
(``HIST_ROW = 16``) are those 13 truth values followed by the specific
force (``H_ACCEL:+3``).
"""

from __future__ import annotations

import math

import numpy as np

from pmrac_mav.config.sensors import SensorsConfig
from pmrac_mav.jit import kernel

from .noise import key_from_rng, normal4

CHANNELS = ("position", "velocity", "attitude", "rates")
N_POS = 0
N_VEL = 3
N_ATT = 6
N_RATES = 9
NOISE_SIZE = 12
M_POS = 0
M_VEL = 3
M_Q = 6
M_OMEGA = 10
MEAS_SIZE = 13
H_ACCEL = 13
HIST_ROW = 16

_NOISE_SLICES = (slice(N_POS, N_POS + 3), slice(N_VEL, N_VEL + 3), slice(N_ATT, N_ATT + 3),
                 slice(N_RATES, N_RATES + 3))
_MEAS_SLICES = (slice(M_POS, M_POS + 3), slice(M_VEL, M_VEL + 3), slice(M_Q, M_Q + 4),
                slice(M_OMEGA, M_OMEGA + 3))
_ATTITUDE = 2  # index of the attitude channel in CHANNELS
_RATES = 3     # index of the rates channel in CHANNELS
_NOISE_OFFSET = (N_POS, N_VEL, N_ATT, N_RATES)
DOMAIN_SAMPLED = 0
"""Counter domain of the rate-sampled channel outputs (:func:`sensor_latest`)."""
DOMAIN_DIRECT = 1
"""Counter domain of :meth:`SensorModel.measure_now` (its own count, independent of the samples)."""


@kernel
def _quat_mul_rotvec(qw, qx, qy, qz, rx, ry, rz):
    """(q ⊗ exp(r)) for a rotation vector r (rad), as 4 scalars."""
    ang = math.sqrt(rx * rx + ry * ry + rz * rz)
    if ang < 1e-8:
        dw = 1.0 - ang * ang / 8.0
        k = 0.5
    else:
        dw = math.cos(0.5 * ang)
        k = math.sin(0.5 * ang) / ang
    dx = k * rx
    dy = k * ry
    dz = k * rz
    return (qw * dw - qx * dx - qy * dy - qz * dz,
            qw * dx + qx * dw + qy * dz - qz * dy,
            qw * dy - qx * dz + qy * dw + qz * dx,
            qw * dz + qx * dy - qy * dx + qz * dw)


@kernel
def sense_channel(c, x_true, noise12, bias12, out13):
    """Channel ``c`` (index in :data:`CHANNELS`) of the noisy measurement of ``x_true`` into ``out13``.

    ``noise12`` holds scaled noise samples, ``bias12`` the constant biases
    (layout ``N_*``; only channel ``c``'s entries are read).  Positions,
    velocities and rates are additive; the attitude is
    ``q ⊗ exp(bias_att) ⊗ exp(noise_att)``, renormalised.
    """
    if c == _ATTITUDE:
        qw, qx, qy, qz = _quat_mul_rotvec(x_true[M_Q], x_true[M_Q + 1], x_true[M_Q + 2], x_true[M_Q + 3],
                                          bias12[N_ATT], bias12[N_ATT + 1], bias12[N_ATT + 2])
        qw, qx, qy, qz = _quat_mul_rotvec(qw, qx, qy, qz,
                                          noise12[N_ATT], noise12[N_ATT + 1], noise12[N_ATT + 2])
        inv = 1.0 / math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        out13[M_Q] = qw * inv
        out13[M_Q + 1] = qx * inv
        out13[M_Q + 2] = qy * inv
        out13[M_Q + 3] = qz * inv
        return
    if c == 0:
        m, n = M_POS, N_POS
    elif c == 1:
        m, n = M_VEL, N_VEL
    else:
        m, n = M_OMEGA, N_RATES
    for i in range(3):
        out13[m + i] = x_true[m + i] + bias12[n + i] + noise12[n + i]


@kernel
def sense(x_true, noise12, bias12, out13):
    """Noisy measurement of the truth ``x_true`` (plant state or history row) into ``out13``: every channel."""
    for c in range(4):
        sense_channel(c, x_true, noise12, bias12, out13)


@kernel
def draw_channel_noise(c, k, key, sigma12, noise12, domain):
    """Scaled noise of sample ``k`` of channel ``c`` into channel ``c``'s entries of ``noise12``.

    ``sigma_c * normal(key, k, c)``, counter-based (:func:`sitl.noise.normal4`): the same
    (key, c, k, domain) always gives the same noise.
    """
    n0, n1, n2, _ = normal4(key, k, c, domain)
    o = _NOISE_OFFSET[c]
    noise12[o] = sigma12[o] * n0
    noise12[o + 1] = sigma12[o + 1] * n1
    noise12[o + 2] = sigma12[o + 2] * n2


@kernel
def history_push(hist_t, hist_x, hist_head, t, x, accel3):
    """Append (t, x[0:13], accel3) to the ring buffer; ``hist_head[0]`` is the newest row."""
    n = hist_t.shape[0]
    h = hist_head[0] + 1
    if h >= n:
        h = 0
    hist_head[0] = h
    hist_t[h] = t
    for j in range(MEAS_SIZE):
        hist_x[h, j] = x[j]
    hist_x[h, H_ACCEL] = accel3[0]
    hist_x[h, H_ACCEL + 1] = accel3[1]
    hist_x[h, H_ACCEL + 2] = accel3[2]


K_NONE = -(2 ** 62)
"""``k_last`` sentinel: the channel has not produced a sample yet."""


@kernel
def _history_row_at(hist_t, t):
    """Index of the newest history entry at or before ``t`` (the oldest if none is; -1 if empty)."""
    best = -1
    best_t = -math.inf
    oldest = -1
    oldest_t = math.inf
    for i in range(hist_t.shape[0]):
        ti = hist_t[i]
        if math.isnan(ti):
            continue
        if ti <= t + 1e-9 and ti > best_t:
            best = i
            best_t = ti
        if ti < oldest_t:
            oldest = i
            oldest_t = ti
    return best if best >= 0 else oldest


@kernel
def sensor_latest(t, period, delay, k_last, enabled, hist_t, hist_x, hist_head, key, sigma12, bias12,
                  held13, held_accel, noise12):
    """The measurement visible at ``t`` into ``held13``/``held_accel`` (rate hold and delay).

    Channel c samples the truth at ``k·period_c`` and shows it ``delay_c``
    later; a new sample k gets the noise of (``key``, c, k) (counter-based,
    drawn here).  ``noise12`` is scratch.  Returns -1 if the history is empty,
    else 0.
    """
    if not enabled:
        h = hist_head[0]
        if math.isnan(hist_t[h]):
            return -1
        for j in range(MEAS_SIZE):
            held13[j] = hist_x[h, j]
        for j in range(3):
            held_accel[j] = hist_x[h, H_ACCEL + j]
        return 0
    for c in range(4):
        k = math.floor((t - delay[c]) / period[c] + 1e-9)
        if k_last[c] != K_NONE and k <= k_last[c]:
            continue
        r = _history_row_at(hist_t, k * period[c])
        if r < 0:
            return -1
        draw_channel_noise(c, k, key, sigma12, noise12, DOMAIN_SAMPLED)
        sense_channel(c, hist_x[r], noise12, bias12, held13)
        if c == _RATES:
            for j in range(3):
                held_accel[j] = hist_x[r, H_ACCEL + j]
        k_last[c] = k
    return 0


class SensorModel:
    """Noise, bias, rate and delay of the four sensor channels (see module docstring).

    ``config=None`` uses the project defaults (``SensorsConfig()``).  Arrays
    reachable for compiled runners: ``key`` (int64 (2,), the noise key drawn
    from ``rng``), ``sigma12``, ``bias12``; per-channel ``period_s`` and
    ``delay_s`` (4,) in :data:`CHANNELS` order; the history ring buffer.
    """

    def __init__(self, config: SensorsConfig | None = None, rng: np.random.Generator | None = None, *,
                 dt_s: float = 1e-3):
        self.config = config if config is not None else SensorsConfig()
        rng = rng if rng is not None else np.random.default_rng(0)
        if not (dt_s > 0.0 and math.isfinite(dt_s)):
            raise ValueError(f"sensor history step dt_s must be > 0, got {dt_s!r}")
        self.dt_s = float(dt_s)
        self.enabled = bool(self.config.enabled)
        chans = [getattr(self.config, name) for name in CHANNELS]
        self.period_s = np.array([1.0 / c.rate_hz for c in chans])
        self.delay_s = np.array([c.delay_s for c in chans])
        self.sigma12 = np.zeros(NOISE_SIZE)
        self.bias12 = np.zeros(NOISE_SIZE)
        if self.enabled:
            for c, sl in zip(chans, _NOISE_SLICES):
                self.sigma12[sl] = c.noise
                self.bias12[sl] = c.bias
        self.key = np.array(key_from_rng(rng), dtype=np.int64)
        self.direct_count = 0
        cap = int(math.ceil(float(np.max(self.delay_s + self.period_s)) / self.dt_s)) + 16
        self.hist_t = np.full(cap, np.nan)
        self.hist_x = np.zeros((cap, HIST_ROW))
        self.hist_head = np.zeros(1, dtype=np.int64)
        self._held = np.zeros(MEAS_SIZE)
        self._held_accel = np.zeros(3)
        self.k_last = np.full(len(CHANNELS), K_NONE, dtype=np.int64)
        self.noise12 = np.zeros(NOISE_SIZE)
        self.reset()

    # --- per-channel timing, for runners -------------------------------------------
    def channel_period_s(self, name: str) -> float:
        return float(self.period_s[CHANNELS.index(name)])

    def channel_delay_s(self, name: str) -> float:
        return float(self.delay_s[CHANNELS.index(name)])

    # --- noise ---------------------------------------------------------------------
    def sample_noise(self, channel: str, k: int) -> np.ndarray:
        """The scaled noise (3,) of sample ``k`` of ``channel`` (what :meth:`latest` adds to that sample)."""
        c = CHANNELS.index(channel)
        out = np.zeros(NOISE_SIZE)
        draw_channel_noise(c, int(k), self.key, self.sigma12, out, DOMAIN_SAMPLED)
        return out[_NOISE_SLICES[c]].copy()

    def measure_now(self, x_true, out: np.ndarray | None = None) -> np.ndarray:
        """One noisy measurement (13,) of ``x_true`` right now (no rate hold, no delay).

        Each call takes the next count of its own counter domain (independent of
        the rate-sampled outputs of :meth:`latest`).
        """
        if out is None:
            out = np.empty(MEAS_SIZE)
        if not self.enabled:
            out[:] = x_true[:MEAS_SIZE]
            return out
        for c in range(len(CHANNELS)):
            draw_channel_noise(c, self.direct_count, self.key, self.sigma12, self.noise12, DOMAIN_DIRECT)
        self.direct_count += 1
        sense(np.ascontiguousarray(x_true, dtype=float), self.noise12, self.bias12, out)
        return out

    # --- history, rate and delay ------------------------------------------------------
    def reset(self) -> None:
        """Forget history and held outputs (the noise of each sample stays a function of its index)."""
        self.hist_t[:] = np.nan
        self.hist_x[:] = 0.0
        self.hist_head[0] = self.hist_t.shape[0] - 1
        self._held[:] = 0.0
        self._held[M_Q] = 1.0
        self._held_accel[:] = 0.0
        self.k_last[:] = K_NONE

    def push(self, t_s: float, x_true, accel_frd=(0.0, 0.0, 0.0)) -> None:
        """Record the truth at time ``t_s`` (call once per physics step, times increasing)."""
        history_push(self.hist_t, self.hist_x, self.hist_head, float(t_s),
                     np.ascontiguousarray(x_true, dtype=float), np.asarray(accel_frd, dtype=float))

    def latest(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """(measurement (13,), specific force (3,)) visible at ``t_s``, from the history."""
        code = sensor_latest(float(t_s), self.period_s, self.delay_s, self.k_last, self.enabled,
                             self.hist_t, self.hist_x, self.hist_head, self.key, self.sigma12,
                             self.bias12, self._held, self._held_accel, self.noise12)
        if code < 0:
            raise RuntimeError("sensor history is empty: push() the truth before sampling")
        return self._held.copy(), self._held_accel.copy()

    def sample(self, x_true, t_s: float, accel_frd=(0.0, 0.0, 0.0)) -> np.ndarray:
        """Push the truth at ``t_s`` and return the measurement (13,) visible then."""
        self.push(t_s, x_true, accel_frd)
        return self.latest(t_s)[0]
