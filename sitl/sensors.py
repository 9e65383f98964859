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

All randomness comes from one seeded ``numpy.random.Generator`` passed in,
pre-drawn in blocks (already scaled by each channel's sigma), so the
:func:`sense` kernel allocates nothing.  ``enabled = false`` gives the exact
truth: no noise, no bias, no rate hold and no delay.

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
_RATES = 3  # index of the rates channel in CHANNELS
DEFAULT_NOISE_BLOCK = 4096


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
def sense(x_true, noise12, bias12, out13):
    """Noisy measurement of the truth ``x_true`` (plant state or history row) into ``out13``.

    ``noise12`` holds already-scaled noise samples, ``bias12`` the constant
    biases (layout ``N_*``).  Positions, velocities and rates are additive;
    the attitude is ``q ⊗ exp(bias_att) ⊗ exp(noise_att)``, renormalised.
    """
    for i in range(3):
        out13[M_POS + i] = x_true[M_POS + i] + bias12[N_POS + i] + noise12[N_POS + i]
        out13[M_VEL + i] = x_true[M_VEL + i] + bias12[N_VEL + i] + noise12[N_VEL + i]
        out13[M_OMEGA + i] = x_true[M_OMEGA + i] + bias12[N_RATES + i] + noise12[N_RATES + i]
    qw, qx, qy, qz = _quat_mul_rotvec(x_true[M_Q], x_true[M_Q + 1], x_true[M_Q + 2], x_true[M_Q + 3],
                                      bias12[N_ATT], bias12[N_ATT + 1], bias12[N_ATT + 2])
    qw, qx, qy, qz = _quat_mul_rotvec(qw, qx, qy, qz,
                                      noise12[N_ATT], noise12[N_ATT + 1], noise12[N_ATT + 2])
    inv = 1.0 / math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    out13[M_Q] = qw * inv
    out13[M_Q + 1] = qx * inv
    out13[M_Q + 2] = qy * inv
    out13[M_Q + 3] = qz * inv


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
SAMPLES_PER_CALL = len(CHANNELS)
"""At most one noise row per channel is drawn by one :func:`sensor_latest` call."""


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
def sensor_latest(t, period, delay, k_last, enabled, hist_t, hist_x, hist_head, noise, noise_idx, bias12,
                  held13, held_accel, scratch):
    """The measurement visible at ``t`` into ``held13``/``held_accel`` (rate hold and delay).

    Channel c samples the truth at ``k·period_c`` and shows it ``delay_c``
    later; each new sample draws one noise row.  The caller guarantees
    ``SAMPLES_PER_CALL`` unused noise rows (see :meth:`SensorModel.ensure_noise`).
    Returns -1 if the history is empty, else 0.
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
        i = noise_idx[0]
        sense(hist_x[r], noise[i], bias12, scratch)
        noise_idx[0] = i + 1
        if c == 0:
            lo, hi = M_POS, M_POS + 3
        elif c == 1:
            lo, hi = M_VEL, M_VEL + 3
        elif c == 2:
            lo, hi = M_Q, M_Q + 4
        else:
            lo, hi = M_OMEGA, M_OMEGA + 3
            for j in range(3):
                held_accel[j] = hist_x[r, H_ACCEL + j]
        for j in range(lo, hi):
            held13[j] = scratch[j]
        k_last[c] = k
    return 0


class SensorModel:
    """Noise, bias, rate and delay of the four sensor channels (see module docstring).

    ``config=None`` uses the project defaults (``SensorsConfig()``).  Arrays
    reachable for compiled runners: ``sigma12``, ``bias12``, ``noise``
    (block x 12, scaled), ``noise_idx``; per-channel ``period_s`` and
    ``delay_s`` (4,) in :data:`CHANNELS` order; the history ring buffer.
    """

    def __init__(self, config: SensorsConfig | None = None, rng: np.random.Generator | None = None, *,
                 dt_s: float = 1e-3, block: int = DEFAULT_NOISE_BLOCK):
        self.config = config if config is not None else SensorsConfig()
        self.rng = rng if rng is not None else np.random.default_rng(0)
        if not (dt_s > 0.0 and math.isfinite(dt_s)):
            raise ValueError(f"sensor history step dt_s must be > 0, got {dt_s!r}")
        self.dt_s = float(dt_s)
        self.block = int(block)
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
        self.noise = np.zeros((0, NOISE_SIZE))
        self.noise_idx = np.zeros(1, dtype=np.int64)
        cap = int(math.ceil(float(np.max(self.delay_s + self.period_s)) / self.dt_s)) + 16
        self.hist_t = np.full(cap, np.nan)
        self.hist_x = np.zeros((cap, HIST_ROW))
        self.hist_head = np.zeros(1, dtype=np.int64)
        self._held = np.zeros(MEAS_SIZE)
        self._held_accel = np.zeros(3)
        self.k_last = np.full(len(CHANNELS), K_NONE, dtype=np.int64)
        self._scratch = np.zeros(MEAS_SIZE)
        self.reset()

    # --- per-channel timing, for runners -------------------------------------------
    def channel_period_s(self, name: str) -> float:
        return float(self.period_s[CHANNELS.index(name)])

    def channel_delay_s(self, name: str) -> float:
        return float(self.delay_s[CHANNELS.index(name)])

    # --- noise ---------------------------------------------------------------------
    def next_noise(self) -> np.ndarray:
        """The next scaled noise vector (12,) (a view into the current block)."""
        i = int(self.noise_idx[0])
        if i >= self.noise.shape[0]:
            self.noise = self.rng.standard_normal((self.block, NOISE_SIZE)) * self.sigma12
            i = 0
        self.noise_idx[0] = i + 1
        return self.noise[i]

    def measure_now(self, x_true, out: np.ndarray | None = None) -> np.ndarray:
        """One noisy measurement (13,) of ``x_true`` right now (no rate hold, no delay)."""
        if out is None:
            out = np.empty(MEAS_SIZE)
        if not self.enabled:
            out[:] = x_true[:MEAS_SIZE]
            return out
        sense(np.ascontiguousarray(x_true, dtype=float), self.next_noise(), self.bias12, out)
        return out

    # --- history, rate and delay ------------------------------------------------------
    def reset(self) -> None:
        """Forget history and held outputs (noise stream continues)."""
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

    def ensure_noise(self) -> None:
        """Draw a new noise block if fewer than ``SAMPLES_PER_CALL`` rows are left.

        Called before every :func:`sensor_latest`, by :meth:`latest` and by the
        compiled in-process runner alike, so both consume the same stream.
        """
        if self.noise.shape[0] - int(self.noise_idx[0]) < SAMPLES_PER_CALL:
            self.noise = self.rng.standard_normal((self.block, NOISE_SIZE)) * self.sigma12
            self.noise_idx[0] = 0

    def latest(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """(measurement (13,), specific force (3,)) visible at ``t_s``, from the history."""
        if self.enabled:
            self.ensure_noise()
        code = sensor_latest(float(t_s), self.period_s, self.delay_s, self.k_last, self.enabled,
                             self.hist_t, self.hist_x, self.hist_head, self.noise, self.noise_idx,
                             self.bias12, self._held, self._held_accel, self._scratch)
        if code < 0:
            raise RuntimeError("sensor history is empty: push() the truth before sampling")
        return self._held.copy(), self._held_accel.copy()

    def sample(self, x_true, t_s: float, accel_frd=(0.0, 0.0, 0.0)) -> np.ndarray:
        """Push the truth at ``t_s`` and return the measurement (13,) visible then."""
        self.push(t_s, x_true, accel_frd)
        return self.latest(t_s)[0]
