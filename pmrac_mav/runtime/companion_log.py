"""The companion's controller log (CSV, the in-process simulator's columns plus companion columns)."""

from __future__ import annotations

import math
import time
from pathlib import Path


class CompanionLog:
    """Controller log: CSV with the in-process simulator's columns (so ``plot`` reads it) plus
    companion columns; one row per outer-loop step, on message time, flushed twice a second.

    ``pos_*``/``vel_*``/attitude are the autopilot's estimates (the companion has no truth);
    ``thrust_act_*``, ``lambda_true_*`` and ``wind_*`` are NaN.
    """

    EXTRA = ("cmd_1", "cmd_2", "cmd_3", "cmd_4", "armed", "offboard", "flying", "safety_hold",
             "rejected", "q_w", "q_x", "q_y", "q_z", "omega_x", "omega_y", "omega_z", "adaptation_frozen")
    FLUSH_EVERY_S = 0.5

    def __init__(self, path: str | Path, meta: dict):
        from ..sim.log import COLUMN_NAMES

        self.columns = tuple(COLUMN_NAMES) + self.EXTRA
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = self.path.open("w")
        for k, v in meta.items():
            self._fh.write(f"# {k}: {v}\n")
        self._fh.write(",".join(self.columns) + "\n")
        self._fh.flush()
        self._last_flush = time.monotonic()
        self.rows = 0

    def write(self, values: dict) -> None:
        if self._fh is None:
            return
        get = values.get
        nan = math.nan
        self._fh.write(",".join(["%.7g" % get(c, nan) for c in self.columns]) + "\n")  # bools: 1 / 0
        self.rows += 1
        now = time.monotonic()
        if now - self._last_flush > self.FLUSH_EVERY_S:
            self._fh.flush()
            self._last_flush = now

    def close(self) -> None:
        if self._fh is not None:
            self._fh.flush()
            self._fh.close()
            self._fh = None
