"""Flight log: one row per outer-loop tick, columns documented in :data:`LOG_COLUMNS`.

Saved as CSV (``# key: value`` metadata lines, then a header row), NPZ
(``data`` 2-D array, ``columns``, ``meta`` JSON) or ULog (``.ulg``, PX4's log
format, topics of :data:`pmrac_mav.logs.ulog.FLIGHT_TOPICS`: Flight Review,
PlotJuggler and pyulog open it), chosen by the file suffix.  All three load
back with :meth:`FlightLog.load` (ULog needs ``pyulog``).

:data:`LOG_COLUMNS` is the one column vocabulary of the project's logs: the
in-process simulator's log, the companion's log (these columns plus its own)
and the SITL's truth log use these names for the same quantities.
:data:`COLUMN_ALIASES` maps older truth-log names onto it, so
``pmrac-mav plot`` reads either.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..core import layout as L
from ..core.collective import collective_pattern
from ..core.mathk import quat_to_euler
from ..jit import kernel
from sitl.dynamics import X_MOTOR, X_OMEGA, X_POS, X_Q, X_VEL


def _cols(prefix, names):
    return [f"{prefix}_{n}" for n in names]


NED = ("n", "e", "d")
FRD = ("x", "y", "z")
ROTORS = ("1", "2", "3", "4")
"""Rotor names of a quad's log; a vehicle with n rotors has ``rotor_names(n)``."""


def rotor_names(n: int) -> tuple[str, ...]:
    return tuple(str(i) for i in range(1, n + 1))


def log_columns(n_rotors: int = 4) -> tuple[tuple[str, str], ...]:
    """The log's columns for a vehicle with ``n_rotors`` rotors (one per-rotor column each)."""
    rotors = rotor_names(n_rotors)
    return tuple(
        [("t_s", "time (s)")]
        + [(c, "true position NED (m)") for c in _cols("pos", NED)]
        + [(c, "reference position NED (m)") for c in _cols("ref", NED)]
        + [(c, "true velocity NED (m/s)") for c in _cols("vel", NED)]
        + [(c, "true attitude, roll/pitch/yaw (rad, ZYX Euler)") for c in ("roll", "pitch", "yaw")]
        + [(c, "rotor thrust sent by the controller (N)") for c in _cols("thrust_cmd", rotors)]
        + [(c, "rotor thrust actually produced, lambda x motor (N)") for c in _cols("thrust_act", rotors)]
        + [(c, "true rotor efficiency lambda") for c in _cols("lambda_true", rotors)]
        + [(c, "estimated effectiveness diag(Lambda_hat) (1 for baseline)") for c in _cols("lambda_hat", rotors)]
        + [(c, "position disturbance estimate theta_d,pos NED (N)") for c in _cols("theta_d_pos", NED)]
        + [(c, "attitude disturbance estimate theta_d,att FRD (N m)") for c in _cols("theta_d_att", FRD)]
        + [(c, "position predictor error v - v_hat (m/s)") for c in _cols("e_pos", NED)]
        + [(c, "attitude predictor error w - w_hat (rad/s)") for c in _cols("e_att", FRD)]
        + [(c, "wind velocity NED (m/s)") for c in _cols("wind", NED)]
        + [("saturated", "1 if a rotor was on a limit at the last inner tick")]
        + [("collective_hat", "collective thrust effectiveness, mean of diag(Lambda_hat): mass-ambiguous in hover "
                              "(1 for baseline)")]
        + [(c, "per-rotor pattern diag(Lambda_hat) / collective_hat (observable from the torques)")
           for c in _cols("pattern_hat", rotors)]
        + [(c, "true body rates FRD (rad/s)") for c in _cols("rate", FRD)]
        + [("rotor_lost", "rotor declared completely lost (1-n; 0: none)")]
        + [("failure_mode", "1 while the relaxed-hover failure mode flies the vehicle")]
        + [("spin_rate", "failure mode: body rate about the spin axis (rad/s)")]
    )


LOG_COLUMNS: tuple[tuple[str, str], ...] = log_columns(4)
COLUMN_NAMES = tuple(c for c, _ in LOG_COLUMNS)
IDX = {c: i for i, c in enumerate(COLUMN_NAMES)}
COLUMN_ALIASES: dict[str, str] = {
    **{f"pos_{a}_m": f"pos_{a}" for a in NED},
    **{f"vel_{a}_m_s": f"vel_{a}" for a in NED},
    **{f"wind_{a}_m_s": f"wind_{a}" for a in NED},
    **{f"lambda_{i}": f"lambda_true_{i}" for i in ROTORS},
    **{f"thrust_{i}_n": f"thrust_act_{i}" for i in ROTORS},
    **{f"cmd_{i}": f"motor_cmd_{i}" for i in ROTORS},
    **{f"q_{a}": f"q{a}" for a in "wxyz"},
}
"""Names used by earlier SITL truth logs and companion logs -> the one vocabulary (:data:`LOG_COLUMNS`,
and the truth log's ``motor_cmd_i``, ``qw..qz``)."""
SUFFIXES = (".csv", ".npz", ".ulg")

# first column of each block of LOG_COLUMNS (compile-time constants of log_row)
C_T = IDX["t_s"]
C_POS = IDX["pos_n"]
C_REF = IDX["ref_n"]
C_VEL = IDX["vel_n"]
C_EULER = IDX["roll"]
C_THRUST_CMD = IDX["thrust_cmd_1"]
C_THRUST_ACT = IDX["thrust_act_1"]
C_LAMBDA_TRUE = IDX["lambda_true_1"]
C_LAMBDA_HAT = IDX["lambda_hat_1"]
C_THETA_D_POS = IDX["theta_d_pos_n"]
C_THETA_D_ATT = IDX["theta_d_att_x"]
C_E_POS = IDX["e_pos_n"]
C_E_ATT = IDX["e_att_x"]
C_WIND = IDX["wind_n"]
C_SATURATED = IDX["saturated"]
C_COLLECTIVE = IDX["collective_hat"]
C_RATE = IDX["rate_x"]
C_ROTOR_LOST = IDX["rotor_lost"]
C_FAILURE_MODE = IDX["failure_mode"]
C_SPIN_RATE = IDX["spin_rate"]


@kernel
def log_row(r, t, x, lam, S, ref_pos, wind_ned):
    """Fill one log row (layout :func:`log_columns` of ``len(lam)`` rotors) from the plant state ``x``
    and controller ``S``."""
    nr = lam.shape[0]
    c_act = C_THRUST_CMD + nr
    c_true = C_THRUST_CMD + 2 * nr
    c_hat = C_THRUST_CMD + 3 * nr
    sh = 4 * nr - 16
    r[C_T] = t
    for j in range(3):
        r[C_POS + j] = x[X_POS + j]
        r[C_REF + j] = ref_pos[j]
        r[C_VEL + j] = x[X_VEL + j]
    r[C_EULER], r[C_EULER + 1], r[C_EULER + 2] = quat_to_euler(x[X_Q], x[X_Q + 1], x[X_Q + 2], x[X_Q + 3])
    for i in range(nr):
        r[C_THRUST_CMD + i] = S[L.S_U + i]
        r[c_act + i] = lam[i] * x[X_MOTOR + i]
        r[c_true + i] = lam[i]
        r[c_hat + i] = S[L.S_LAM_HAT + i]
    for j in range(3):
        r[C_THETA_D_POS + sh + j] = S[L.S_TH_D_POS + j]
        r[C_THETA_D_ATT + sh + j] = S[L.S_TH_D_ATT + j]
        r[C_E_POS + sh + j] = S[L.S_E_POS + j]
        r[C_E_ATT + sh + j] = S[L.S_E_ATT + j]
        r[C_WIND + sh + j] = wind_ned[j]
    r[C_SATURATED + sh] = S[L.S_SATURATED]
    # collective + pattern (core.collective), the pattern written in place, after the collective
    c_coll = C_COLLECTIVE + sh
    r[c_coll] = collective_pattern(S[L.S_LAM_HAT:L.S_LAM_HAT + nr], nr, r[c_coll + 1:c_coll + 1 + nr])
    # complete rotor loss (core.rotor_loss), after the n pattern columns
    sh2 = sh + nr - 4
    for j in range(3):
        r[C_RATE + sh2 + j] = x[X_OMEGA + j]
    r[C_ROTOR_LOST + sh2] = S[L.S_RL_ROTOR]
    r[C_FAILURE_MODE + sh2] = S[L.S_RL_MODE]
    r[C_SPIN_RATE + sh2] = S[L.S_RL_SPIN]


class FlightLog:
    """A table of floats with named columns and run metadata."""

    def __init__(self, data: np.ndarray, meta: dict | None = None, columns=COLUMN_NAMES):
        self.data = data
        self.meta = dict(meta or {})
        self.columns = tuple(columns)
        self._idx = {c: i for i, c in enumerate(self.columns)}

    @classmethod
    def allocate(cls, n_rows: int, meta: dict | None = None, n_rotors: int = 4) -> "FlightLog":
        cols = COLUMN_NAMES if n_rotors == 4 else tuple(c for c, _ in log_columns(n_rotors))
        return cls(np.full((n_rows, len(cols)), np.nan), meta, cols)

    @property
    def rotors(self) -> tuple[str, ...]:
        """Rotor names of the per-rotor columns ("1".."n"; a quad's log without them: "1".."4")."""
        names = tuple(c[len("thrust_cmd_"):] for c in self.columns if c.startswith("thrust_cmd_"))
        return names or ROTORS

    def __len__(self) -> int:
        return self.data.shape[0]

    def col(self, name: str) -> np.ndarray:
        return self.data[:, self._idx[name]]

    def cols(self, prefix: str, names=NED) -> np.ndarray:
        return np.column_stack([self.col(f"{prefix}_{n}") for n in names])

    @property
    def t(self) -> np.ndarray:
        return self.col("t_s")

    def record(self, i: int, t: float, plant, ctrl, ref_pos, wind_ned) -> None:
        """Fill row ``i`` from the plant truth and the controller state."""
        log_row(self.data[i], float(t), plant.x, plant.lam, ctrl.S, np.asarray(ref_pos, dtype=float),
                wind_ned)

    def truncate(self, n: int) -> None:
        self.data = self.data[:n]

    # ------------------------------------------------------------------ files
    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.suffix == ".ulg":
            self._save_ulog(path)
        elif path.suffix == ".npz":
            np.savez_compressed(path, data=self.data, columns=np.array(self.columns),
                                meta=json.dumps(self.meta))
        else:
            with path.open("w", encoding="utf-8") as fh:
                for k, v in self.meta.items():
                    fh.write(f"# {k}: {v}\n")
                fh.write(",".join(self.columns) + "\n")
                np.savetxt(fh, self.data, delimiter=",", fmt="%.9g")
                fh.flush()
        return path

    def _save_ulog(self, path: Path) -> None:
        from ..logs.ulog import FlightULog

        info = {k: str(v) for k, v in self.meta.items() if k.isidentifier()}
        if "scenario" in info:
            info["pmrac_scenario"] = info.pop("scenario")
        with FlightULog(path, columns=self.columns, info=info) as ul:
            idx = self._idx
            for row in self.data:
                ul.write_row(int(round(float(row[idx["t_s"]]) * 1e6)),
                             lambda c, d, row=row: float(row[idx[c]]) if c in idx else d)

    @classmethod
    def _load_ulog(cls, path: Path) -> "FlightLog":
        try:
            from pyulog import ULog
        except ImportError:
            raise ValueError("reading ULog needs pyulog (pip install pyulog)") from None
        from ..logs.ulog import flight_topics

        try:
            ul = ULog(str(path))
        except Exception as exc:  # pyulog raises bare exceptions on corrupt files
            raise ValueError(f"not a readable ULog file ({exc})") from None
        data = {d.name: d.data for d in ul.data_list if d.multi_id == 0}
        n_rot = sum(1 for k in data.get("pmrac_thrust", {}) if k.startswith("cmd[")) or len(ROTORS)
        spec = dict(flight_topics(rotor_names(n_rot)))
        first = next((n for n in spec if n in data), None)
        if first is None:
            raise ValueError("no pmrac-mav topics in this ULog file")
        t = np.asarray(data[first]["timestamp"], dtype=float)
        cols, arrays = ["t_s"], [t / 1e6]
        for name, fields in spec.items():
            if name not in data or len(data[name]["timestamp"]) != len(t):
                continue
            for fname, _, columns in fields:
                for i, c in enumerate(columns):
                    key = fname if len(columns) == 1 else f"{fname}[{i}]"
                    if key in data[name]:
                        cols.append(c)
                        arrays.append(np.asarray(data[name][key], dtype=float))
        meta = {k: v for k, v in ul.msg_info_dict.items() if isinstance(v, (str, int, float))}
        for k in [k for k in meta if k.startswith("pmrac_")]:  # our own info keys, e.g. pmrac_controller
            meta.setdefault(k[len("pmrac_"):], meta[k])
        if ul.logged_messages and "events" not in meta:  # e.g. the companion's phase changes
            meta["events"] = json.dumps([[m.timestamp / 1e6, m.message] for m in ul.logged_messages],
                                        ensure_ascii=False)
        return cls(np.column_stack(arrays), meta, cols)

    @classmethod
    def load(cls, path: str | Path) -> "FlightLog":
        path = Path(path)
        if path.suffix == ".ulg":
            return cls._load_ulog(path)
        if path.suffix == ".npz":
            with np.load(path, allow_pickle=False) as z:
                return cls(z["data"], json.loads(str(z["meta"])), [str(c) for c in z["columns"]])
        meta = {}
        with path.open(encoding="utf-8") as fh:
            line = fh.readline()
            while line.startswith("#"):
                k, _, v = line[1:].partition(":")
                meta[k.strip()] = v.strip()
                line = fh.readline()
            columns = [COLUMN_ALIASES.get(c, c) for c in line.strip().split(",")]
            body = fh.read()
        try:
            data = np.loadtxt(body.splitlines(), delimiter=",", ndmin=2)
        except ValueError:  # a text column (e.g. the truth log's flight mode): NaN there
            data = np.atleast_2d(np.genfromtxt(body.splitlines(), delimiter=",", dtype=float))
            if data.size == 0:
                data = np.zeros((0, len(columns)))
        if data.shape[1] != len(columns):
            raise ValueError(f"{data.shape[1]} values per row but {len(columns)} column names")
        return cls(data, meta, columns)
