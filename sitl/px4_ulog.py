"""Hover error of a PX4 SIH flight from PX4's own ULog: truth vs estimate vs set-point, per axis.

    python -m sitl.px4_ulog LOG.ulg [--hover-from S] [--hover-s 20] [--companion-ref N,E,D]

A developer tool for measurements against real PX4 (needs ``pyulog``).
SIH publishes its ground truth (``vehicle_local_position_groundtruth``) and PX4's
logger records it beside EKF2's ``vehicle_local_position``, so one log answers
where the error comes from: the estimate (estimate − truth), the position loop
(estimate − set-point, what a controller sees) or both (truth − set-point, what
the vehicle does). The hover window starts ``--hover-from`` seconds after the
first sample with ``z`` more than 2 m above the start (default 7 s: take-off and
settling) and lasts ``--hover-s``. The set-point is ``trajectory_setpoint``
(PX4's own position controller) or, with ``--companion-ref N,E,D``, a fixed
point in the estimate's frame (a companion's hover reference).
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np


def _series(ulog, name: str, fields: list[str]):
    for d in ulog.data_list:
        if d.name == name and d.multi_id == 0:
            return d.data["timestamp"] * 1e-6, np.column_stack([d.data[f] for f in fields])
    return None, None


def _stats(e: np.ndarray) -> dict:
    n = np.linalg.norm(e, axis=1)
    return {"max_m": round(float(n.max()), 3), "rms_m": round(float(np.sqrt(np.mean(n ** 2))), 3),
            "max_ned_m": np.abs(e).max(axis=0).round(3).tolist(),
            "rms_ned_m": np.sqrt(np.mean(e ** 2, axis=0)).round(3).tolist(),
            "mean_ned_m": e.mean(axis=0).round(3).tolist()}


def analyse(path: str, hover_from_s: float = 7.0, hover_s: float = 20.0, companion_ref=None,
            climb_m: float = 2.0) -> dict:
    """Per-axis errors of one log (see module docstring); SystemExit with one line if it cannot."""
    from pyulog import ULog

    ulog = ULog(path, ["vehicle_local_position", "vehicle_local_position_groundtruth", "trajectory_setpoint",
                       "vehicle_attitude_groundtruth"])
    t_est, est = _series(ulog, "vehicle_local_position", ["x", "y", "z"])
    t_tru, tru = _series(ulog, "vehicle_local_position_groundtruth", ["x", "y", "z"])
    if t_est is None or t_tru is None:
        raise SystemExit(f"{path}: no vehicle_local_position / _groundtruth (not a SIH log?)")
    up = np.nonzero(est[:, 2] < est[0, 2] - climb_m)[0]
    if not len(up):
        raise SystemExit(f"{path}: the vehicle never climbed {climb_m} m")
    t0 = t_est[up[0]] + hover_from_s
    m = (t_est >= t0) & (t_est <= t0 + hover_s)
    t = t_est[m]
    est_w = est[m]
    tru_w = np.column_stack([np.interp(t, t_tru, tru[:, i]) for i in range(3)])
    # the estimate's origin is set from a noisy first GPS fix; SIH's truth has its own: compare shapes
    # (offset = mean over the whole log before take-off, where both are at rest on the ground)
    pre = t_est < t_est[up[0]] - 3.0
    tru_pre = np.column_stack([np.interp(t_est[pre], t_tru, tru[:, i]) for i in range(3)])
    offset = (est[pre] - tru_pre).mean(axis=0) if pre.any() else np.zeros(3)
    out = {"log": path, "hover_window_s": round(float(t[-1] - t[0]), 2), "origin_offset_ned_m": offset.round(3).tolist(),
           "estimate_minus_truth": _stats(est_w - tru_w - offset)}
    t_att, q = _series(ulog, "vehicle_attitude_groundtruth", ["q[0]", "q[1]", "q[2]", "q[3]"])
    if t_att is not None:
        w, x, y, z = q.T
        rp = np.degrees(np.column_stack([np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)),
                                         np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))]))
        ma = (t_att >= t0) & (t_att <= t0 + hover_s)
        out["truth_roll_pitch_std_deg"] = rp[ma].std(axis=0).round(2).tolist()
    if companion_ref is not None:
        sp = np.broadcast_to(np.asarray(companion_ref, float), est_w.shape)
        out["setpoint"] = "companion reference"
    else:
        t_sp, sp_all = _series(ulog, "trajectory_setpoint", ["position[0]", "position[1]", "position[2]"])
        if t_sp is None:
            return out
        sp = np.column_stack([np.interp(t, t_sp, sp_all[:, i]) for i in range(3)])
        out["setpoint"] = "trajectory_setpoint"
    ok = np.all(np.isfinite(sp), axis=1)
    out["estimate_minus_setpoint"] = _stats((est_w - sp)[ok])
    out["truth_minus_setpoint"] = _stats((tru_w + offset - sp)[ok])
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log")
    ap.add_argument("--hover-from", type=float, default=7.0)
    ap.add_argument("--hover-s", type=float, default=20.0)
    ap.add_argument("--companion-ref", help="N,E,D of a fixed hover reference (estimate frame)")
    a = ap.parse_args(argv)
    ref = [float(x) for x in a.companion_ref.split(",")] if a.companion_ref else None
    print(json.dumps(analyse(a.log, a.hover_from, a.hover_s, ref)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
