"""Wind model, DESIGN §3: mean NED vector + Gauss–Markov turbulence + 1-cos gusts.

``wind(t) = mean + w_turb(t) + Σ_k gust_k(t)``

- Turbulence, per NED axis i, first-order Gauss–Markov with intensity
  ``sigma_i`` (stationary standard deviation, m/s) and correlation time
  ``tau_i`` (s), exactly discretised:
  ``a = exp(-dt/tau)``, ``w ← a w + sigma sqrt(1 - a²) n``, ``n ~ N(0, 1)``
  (drawn in blocks from the run's seeded ``numpy.random.Generator``; never the
  global RNG).  The state starts at zero (calm) and reaches its stationary
  statistics after a few ``tau``.  ``tau <= 0`` gives white noise.
- Discrete gusts ("1-cos", as in MIL-F-8785C / CS-25): amplitude ``A`` (NED
  vector, m/s), start ``t0``, duration ``T``:
  ``A/2 (1 - cos(2π (t - t0)/T))`` for ``t0 <= t <= t0 + T``, zero outside;
  the peak ``A`` is reached at ``t0 + T/2``.

Wind parameter layout (``wind_prm``, ``WIND_PRM_SIZE``)::

    [WP_MEAN  : +3]  mean wind NED (m/s)
    [WP_SIGMA : +3]  turbulence intensity per NED axis (m/s)
    [WP_TAU   : +3]  turbulence time constant per axis (s)
    [WP_N_GUSTS]     number of gust slots in use (<= GUST_CAPACITY)
    [WP_GUSTS + GUST_STRIDE*k + (G_AMP:+3, G_START, G_DURATION)]  gust k
"""

from __future__ import annotations

import math

import numpy as np

from pmrac_mav.jit import kernel
from pmrac_mav.model.wind import wind_from_speed_dir  # noqa: F401  (re-exported: the plant's users)

GUST_CAPACITY = 8
WP_MEAN = 0
WP_SIGMA = 3
WP_TAU = 6
WP_N_GUSTS = 9
WP_GUSTS = 10
GUST_STRIDE = 5
G_AMP = 0
G_START = 3
G_DURATION = 4
WIND_PRM_SIZE = WP_GUSTS + GUST_STRIDE * GUST_CAPACITY

DEFAULT_NOISE_BLOCK = 4096


@kernel
def wind_step(wind_state, wind_prm, noise3, t, dt, out_wind_ned):
    """Advance the turbulence state by ``dt`` and write the wind for the step starting at ``t``.

    ``wind_state`` (3,) turbulence state (m/s, updated in place), ``noise3``
    (3,) standard normal samples, ``out_wind_ned`` (3,) the total wind.
    """
    for i in range(3):
        sig = wind_prm[WP_SIGMA + i]
        if sig > 0.0:
            tau = wind_prm[WP_TAU + i]
            if tau > 0.0:
                a = math.exp(-dt / tau)
            else:
                a = 0.0
            wind_state[i] = a * wind_state[i] + sig * math.sqrt(1.0 - a * a) * noise3[i]
        else:
            wind_state[i] = 0.0
        out_wind_ned[i] = wind_prm[WP_MEAN + i] + wind_state[i]
    n_gusts = int(wind_prm[WP_N_GUSTS])
    for k in range(n_gusts):
        o = WP_GUSTS + GUST_STRIDE * k
        t0 = wind_prm[o + G_START]
        dur = wind_prm[o + G_DURATION]
        if dur > 0.0 and t >= t0 and t <= t0 + dur:
            s = 0.5 * (1.0 - math.cos(2.0 * math.pi * (t - t0) / dur))
            out_wind_ned[0] += s * wind_prm[o + G_AMP]
            out_wind_ned[1] += s * wind_prm[o + G_AMP + 1]
            out_wind_ned[2] += s * wind_prm[o + G_AMP + 2]


def _vec3(value, name: str) -> np.ndarray:
    v = np.asarray(value, dtype=float)
    if v.ndim == 0:
        v = np.full(3, float(v))
    if v.shape != (3,):
        raise ValueError(f"{name} must be a scalar or 3 values (N, E, D), got shape {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{name} must be finite, got {v.tolist()}")
    return v


class WindModel:
    """Holds the wind arrays used by :func:`wind_step` and edits them safely.

    Arrays (reachable for compiled runners): ``prm`` (``WIND_PRM_SIZE``),
    ``state`` (3, turbulence), ``noise`` (block x 3 standard normals),
    ``noise_idx`` (int64 (1,), next unused row), ``wind_ned`` (3, last output).
    """

    def __init__(self, rng: np.random.Generator | None = None, *, mean_ned_m_s=(0.0, 0.0, 0.0),
                 turbulence_m_s=0.0, tau_s=1.0, block: int = DEFAULT_NOISE_BLOCK):
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.block = int(block)
        self.prm = np.zeros(WIND_PRM_SIZE, dtype=float)
        self.state = np.zeros(3, dtype=float)
        self.wind_ned = np.zeros(3, dtype=float)
        self.noise = np.zeros((0, 3), dtype=float)
        self.noise_idx = np.zeros(1, dtype=np.int64)
        self.set_mean(mean_ned_m_s)
        self.set_turbulence(turbulence_m_s, tau_s)
        self.wind_ned[:] = self.prm[WP_MEAN:WP_MEAN + 3]

    # --- configuration --------------------------------------------------------
    @property
    def mean_ned_m_s(self) -> np.ndarray:
        return self.prm[WP_MEAN:WP_MEAN + 3].copy()

    @property
    def n_gusts(self) -> int:
        return int(self.prm[WP_N_GUSTS])

    def set_mean(self, mean_ned_m_s) -> None:
        self.prm[WP_MEAN:WP_MEAN + 3] = _vec3(mean_ned_m_s, "mean wind (m/s)")

    def set_turbulence(self, sigma_m_s, tau_s=1.0) -> None:
        """Intensity (m/s, scalar or per NED axis) and time constant (s) of the turbulence."""
        sig = _vec3(sigma_m_s, "turbulence intensity (m/s)")
        tau = _vec3(tau_s, "turbulence time constant (s)")
        if np.any(sig < 0.0):
            raise ValueError(f"turbulence intensity must be >= 0 m/s, got {sig.tolist()}")
        if np.any(tau < 0.0):
            raise ValueError(f"turbulence time constant must be >= 0 s, got {tau.tolist()}")
        self.prm[WP_SIGMA:WP_SIGMA + 3] = sig
        self.prm[WP_TAU:WP_TAU + 3] = tau

    def add_gust(self, amplitude_ned_m_s, start_s: float, duration_s: float,
                 now_s: float | None = None) -> None:
        """Add a 1-cos gust; with ``now_s`` gusts already over are dropped first to make room."""
        amp = _vec3(amplitude_ned_m_s, "gust amplitude (m/s)")
        if not (math.isfinite(start_s) and math.isfinite(duration_s)) or duration_s <= 0.0:
            raise ValueError(f"gust needs a finite start and a duration > 0 s, "
                             f"got {start_s!r}, {duration_s!r}")
        if now_s is not None:
            self.prune_gusts(now_s)
        n = self.n_gusts
        if n >= GUST_CAPACITY:
            raise ValueError(f"at most {GUST_CAPACITY} gusts can be active at once")
        o = WP_GUSTS + GUST_STRIDE * n
        self.prm[o + G_AMP:o + G_AMP + 3] = amp
        self.prm[o + G_START] = start_s
        self.prm[o + G_DURATION] = duration_s
        self.prm[WP_N_GUSTS] = n + 1

    def prune_gusts(self, now_s: float) -> None:
        """Drop gusts that ended before ``now_s``."""
        keep = []
        for k in range(self.n_gusts):
            o = WP_GUSTS + GUST_STRIDE * k
            if self.prm[o + G_START] + self.prm[o + G_DURATION] >= now_s:
                keep.append(self.prm[o:o + GUST_STRIDE].copy())
        self.clear_gusts()
        for k, g in enumerate(keep):
            o = WP_GUSTS + GUST_STRIDE * k
            self.prm[o:o + GUST_STRIDE] = g
        self.prm[WP_N_GUSTS] = len(keep)

    def clear_gusts(self) -> None:
        self.prm[WP_GUSTS:] = 0.0
        self.prm[WP_N_GUSTS] = 0

    def reset(self) -> None:
        """Calm turbulence state (keeps mean, intensity and gusts)."""
        self.state[:] = 0.0
        self.wind_ned[:] = self.prm[WP_MEAN:WP_MEAN + 3]

    # --- noise and stepping -----------------------------------------------------
    def remaining(self) -> int:
        return self.noise.shape[0] - int(self.noise_idx[0])

    def ensure_noise(self, n: int = 1) -> None:
        """Make sure at least ``min(n, block)`` unused noise rows are available."""
        if self.remaining() < min(max(n, 1), self.block):
            self.noise = self.rng.standard_normal((self.block, 3))
            self.noise_idx[0] = 0

    def step(self, t_s: float, dt_s: float) -> np.ndarray:
        """Python-level single step: the wind (NED, m/s) for the step starting at ``t_s``."""
        self.ensure_noise(1)
        i = int(self.noise_idx[0])
        wind_step(self.state, self.prm, self.noise[i], t_s, dt_s, self.wind_ned)
        self.noise_idx[0] = i + 1
        return self.wind_ned.copy()
