"""The companion's controller log: CSV (the in-process simulator's columns plus companion columns) and/or
ULog (PX4's format, :mod:`pmrac_mav.logs.ulog`: Flight Review, PlotJuggler, pyulog)."""

from __future__ import annotations

import math
import time
from pathlib import Path


class CompanionLog:
    """Controller log: one row per outer-loop step, on message time, flushed twice a second.

    ``path``: CSV with the in-process simulator's columns (so ``plot`` reads it) plus companion
    columns (None: no CSV); ``ulog``: the same rows as a ULog file (None: none), with the phase
    changes and warnings as log messages (:meth:`event`).

    ``pos_*``/``vel_*``/attitude are the autopilot's estimates (the companion has no truth);
    ``thrust_act_*``, ``lambda_true_*`` and ``wind_*`` are NaN.
    """

    EXTRA = ("motor_cmd_1", "motor_cmd_2", "motor_cmd_3", "motor_cmd_4", "armed", "offboard", "flying",
             "safety_hold", "rejected", "qw", "qx", "qy", "qz", "omega_x", "omega_y", "omega_z",
             "adaptation_frozen")
    """Companion columns, named as the SITL's truth log names them (:data:`sitl.truth_log.TRUTH_LOG_COLUMNS`:
    ``motor_cmd_i`` normalised 0..1, ``qw..qz``, ``omega_*`` rad/s FRD)."""
    ULOG_EXTRA = {"pmrac_companion": [
        ("cmd", "float", ("motor_cmd_1", "motor_cmd_2", "motor_cmd_3", "motor_cmd_4")),
        ("armed", "uint8_t", ("armed",)),
        ("offboard", "uint8_t", ("offboard",)), ("flying", "uint8_t", ("flying",)),
        ("safety_hold", "uint8_t", ("safety_hold",)), ("adaptation_frozen", "uint8_t", ("adaptation_frozen",)),
        ("rejected", "uint32_t", ("rejected",)), ("q", "float", ("qw", "qx", "qy", "qz")),
        ("omega", "float", ("omega_x", "omega_y", "omega_z"))]}
    FLUSH_EVERY_S = 0.5

    def __init__(self, path: str | Path | None, meta: dict, *, ulog: str | Path | None = None):
        from ..sim.log import COLUMN_NAMES

        self.columns = tuple(COLUMN_NAMES) + self.EXTRA
        self.path = Path(path) if path is not None else None
        self._fh = None
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fh = self.path.open("w")
            for k, v in meta.items():
                self._fh.write(f"# {k}: {v}\n")
            self._fh.write(",".join(self.columns) + "\n")
            self._fh.flush()
        self._ulog = None
        if ulog is not None:
            from ..logs.ulog import FlightULog

            Path(ulog).parent.mkdir(parents=True, exist_ok=True)
            self._ulog = FlightULog(ulog, columns=self.columns, extra=self.ULOG_EXTRA,
                                    info={f"pmrac_{k}": str(v) for k, v in meta.items()})
        self._last_flush = time.monotonic()
        self._last_t_us = 0
        self.rows = 0

    def write(self, values: dict) -> None:
        get = values.get
        if self._fh is not None:
            nan = math.nan
            self._fh.write(",".join(["%.7g" % get(c, nan) for c in self.columns]) + "\n")  # bools: 1 / 0
        if self._ulog is not None:
            t_us = max(int(round(values["t_s"] * 1e6)), self._last_t_us)  # ULog time never goes back
            self._last_t_us = t_us
            self._ulog.write_row(t_us, lambda c, d: float(get(c, d)))
        self.rows += 1
        now = time.monotonic()
        if now - self._last_flush > self.FLUSH_EVERY_S:
            self.flush()
            self._last_flush = now

    def event(self, text: str, level: str = "INFO") -> None:
        """A phase change or warning, at the time of the last row (ULog only)."""
        if self._ulog is not None:
            self._ulog.log(text, self._last_t_us, level)

    def flush(self) -> None:
        if self._fh is not None:
            self._fh.flush()
        if self._ulog is not None:
            self._ulog.flush()

    def close(self) -> None:
        if self._fh is not None:
            self._fh.flush()
            self._fh.close()
            self._fh = None
        if self._ulog is not None:
            self._ulog.close()
            self._ulog = None
