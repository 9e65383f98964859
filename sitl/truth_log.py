"""The SITL's truth log (``--log``): the plant's true state as CSV at LOG_RATE_HZ (simulated time)."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

TRUTH_LOG_COLUMNS = (["t_s", "armed", "mode", "pos_n_m", "pos_e_m", "pos_d_m", "vel_n_m_s", "vel_e_m_s",
                      "vel_d_m_s", "qw", "qx", "qy", "qz", "p_rad_s", "q_rad_s", "r_rad_s"]
                     + [f"lambda_{i}" for i in range(1, 5)] + [f"cmd_{i}" for i in range(1, 5)]
                     + [f"thrust_{i}_n" for i in range(1, 5)] + ["wind_n_m_s", "wind_e_m_s", "wind_d_m_s"]
                     + ["scenario_t_s"])
"""Columns of the SITL's truth log (``--log``); ``scenario_t_s`` is the scenario timeline's time
(NaN before it starts), i.e. the in-process simulator's ``t_s``."""

FLUSH_PERIOD_S = 0.5
"""Wall-clock period of the log's flush (a killed SITL loses at most this much)."""


class TruthLog:
    """CSV writer of :data:`TRUTH_LOG_COLUMNS` rows from a :class:`sitl.core.VehicleCore`."""

    def __init__(self, path):
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = path.open("w", newline="")
        self._writer = csv.writer(self._fh)
        self._writer.writerow(TRUTH_LOG_COLUMNS)
        self._last_flush = 0.0

    def write(self, core, t: float) -> None:
        x = core.plant.truth()
        c = core.commander
        row = [f"{t:.4f}", int(c.armed), c.mode_name]
        row += [f"{v:.5f}" for v in np.concatenate([x.pos_ned_m, x.vel_ned_m_s, x.q_wxyz, x.omega_frd_rad_s])]
        row += [f"{v:.4f}" for v in core.plant.efficiency]
        row += [f"{v:.4f}" for v in core.motor_cmd]
        row += [f"{v:.4f}" for v in core.plant.applied_thrust_n]
        row += [f"{v:.3f}" for v in core.plant.wind.wind_ned]
        row.append(f"{t - core.timeline_origin_s():.4f}" if core.timeline_start is not None else "nan")
        self._writer.writerow(row)

    def flush(self, wall: float) -> None:
        if wall - self._last_flush > FLUSH_PERIOD_S:
            self._last_flush = wall
            self._fh.flush()

    def close(self) -> None:
        self._fh.flush()
        self._fh.close()
