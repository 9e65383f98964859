"""Wind conventions, one source: NED wind vector <-> speed and from-direction.

The direction is meteorological (where the wind blows FROM, degrees clockwise
from north), as ArduPilot's ``SIM_WIND_DIR`` and INTERFACES §3.
"""

from __future__ import annotations

import math

import numpy as np


def wind_from_speed_dir(speed_m_s: float, from_deg: float, down_m_s: float = 0.0) -> np.ndarray:
    """Mean NED wind from a speed and the direction it blows FROM (meteorological).

    From 0° (north) it blows south, ``(-speed, 0, 0)``; from 270° (west) it
    blows east, ``(0, +speed, 0)`` (ArduPilot's ``SIM_WIND_DIR``).
    """
    if not (math.isfinite(speed_m_s) and math.isfinite(from_deg) and math.isfinite(down_m_s)):
        raise ValueError(f"wind speed/direction must be finite, got {speed_m_s!r}, {from_deg!r}")
    if speed_m_s < 0.0:
        raise ValueError(f"wind speed must be >= 0 m/s, got {speed_m_s!r}")
    a = math.radians(from_deg)
    v = np.array([-speed_m_s * math.cos(a), -speed_m_s * math.sin(a), down_m_s])
    v[np.abs(v) < 1e-12 * max(speed_m_s, 1.0)] = 0.0  # exact zeros at the cardinal directions
    return v + 0.0  # no negative zeros


def horizontal_wind(mean_ned) -> tuple[float, float]:
    """Speed and from-direction (deg) of the horizontal part of a NED wind vector."""
    n, e = float(mean_ned[0]), float(mean_ned[1])
    speed = math.hypot(n, e)
    return speed, (math.degrees(math.atan2(-e, -n)) % 360.0) if speed > 1e-9 else 0.0
