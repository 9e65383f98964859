"""The SITL's truth log (``--log``): the plant's true state as CSV at LOG_RATE_HZ (simulated time)."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from pmrac_mav.core.mathk import euler
from pmrac_mav.sim.log import NED, ROTORS

TRUTH_LOG_COLUMNS = (["t_s", "armed", "mode"] + [f"pos_{a}" for a in NED] + [f"vel_{a}" for a in NED]
                     + ["roll", "pitch", "yaw", "qw", "qx", "qy", "qz", "omega_x", "omega_y", "omega_z"]
                     + [f"lambda_true_{i}" for i in ROTORS] + [f"motor_cmd_{i}" for i in ROTORS]
                     + [f"thrust_cmd_{i}" for i in ROTORS] + [f"thrust_act_{i}" for i in ROTORS]
                     + [f"wind_{a}" for a in NED] + ["scenario_t_s"])
"""Columns of the SITL's truth log (``--log``), in the vocabulary of ``pmrac-mav sim --log``
(:data:`pmrac_mav.sim.log.LOG_COLUMNS`: position, velocity NED in m and m/s, ZYX Euler angles and
body rates FRD in rad and rad/s, rotor thrust commanded and produced in N, true efficiency, wind
NED in m/s), plus what only the SITL knows: ``armed``, the PX4 ``mode``, the quaternion
``qw..qz``, the normalised motor command ``motor_cmd_i`` (0..1) and ``scenario_t_s``, the
scenario timeline's time (NaN before it starts), i.e. the in-process simulator's ``t_s``."""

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
        row += [f"{v:.5f}" for v in np.concatenate([x.pos_ned_m, x.vel_ned_m_s])]
        row += [f"{v:.5f}" for v in euler(x.q_wxyz)]
        row += [f"{v:.5f}" for v in np.concatenate([x.q_wxyz, x.omega_frd_rad_s])]
        row += [f"{v:.4f}" for v in core.plant.efficiency]
        row += [f"{v:.4f}" for v in core.motor_cmd]
        row += [f"{v:.4f}" for v in core.thrust_cmd]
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
