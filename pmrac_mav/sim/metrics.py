"""Flight metrics (INTERFACES §5) and step-response figures of merit."""

from __future__ import annotations

import numpy as np

SETTLE_BAND_M = 0.1
LAMBDA_SETTLE_WINDOW_S = 5.0
MEAN_WINDOW_S = 10.0
ROTORS = ("1", "2", "3", "4")


def _position_error(log) -> np.ndarray:
    return log.cols("pos") - log.cols("ref")


def flight_metrics(log, first_event_s: float | None, last_event_s: float | None,
                   adaptive: bool) -> dict:
    """Peak/RMS position error, post-event peak, settling after the last event, final estimates.

    ``post_event_peak_m`` is the largest error after the first event (null if
    there is none); ``settle_s`` the time after the last event (or after t = 0
    if there are no events) until the error stays under 0.1 m (null if never);
    ``lambda_err_max_after_5s`` (adaptive only) the largest ``|λ̂_i - λ_i|`` per
    rotor from 5 s after the last event to the end.
    """
    t = log.t
    err = _position_error(log)
    norm = np.linalg.norm(err, axis=1)
    out: dict = {}
    if len(t) == 0:
        return {"pos_err_peak_m": None, "pos_err_rms_m": None, "pos_err_peak_ned_m": None,
                "post_event_peak_m": None, "settle_s": None, "lambda_true_final": None,
                "lambda_hat_final": None, "theta_d_pos_hat_final_n": None,
                "lambda_err_max_after_5s": None, "lambda_hat_mean10": None,
                "theta_d_pos_mean10_n": None, "collective_hat_mean10": None,
                "pattern_hat_mean10": None, "lambda_true_mean10": None}
    out["pos_err_peak_m"] = float(norm.max())
    out["pos_err_rms_m"] = float(np.sqrt(np.mean(norm ** 2)))
    out["pos_err_peak_ned_m"] = np.abs(err).max(axis=0).tolist()
    if first_event_s is not None and np.any(t >= first_event_s):
        out["post_event_peak_m"] = float(norm[t >= first_event_s].max())
    else:
        out["post_event_peak_m"] = None
    t_ref = last_event_s if last_event_s is not None else 0.0
    out["settle_s"] = settle_time(t, norm, t_ref, SETTLE_BAND_M)
    rotors = getattr(log, "rotors", ROTORS)
    out["lambda_true_final"] = log.cols("lambda_true", rotors)[-1].tolist()
    out["lambda_hat_final"] = (log.cols("lambda_hat", rotors)[-1].tolist()
                               if adaptive else None)
    out["theta_d_pos_hat_final_n"] = log.cols("theta_d_pos")[-1].tolist() if adaptive else None
    # 10 s means: a single final sample of a noisy estimate says little
    m10 = t >= t[-1] - MEAN_WINDOW_S
    lam_true = log.cols("lambda_true", rotors)
    out["lambda_true_mean10"] = lam_true[m10].mean(axis=0).tolist()
    if adaptive:
        lam_hat = log.cols("lambda_hat", rotors)[m10].mean(axis=0)
        coll = float(lam_hat.mean())
        out["lambda_hat_mean10"] = lam_hat.tolist()
        out["collective_hat_mean10"] = coll
        out["pattern_hat_mean10"] = (lam_hat / coll).tolist() if coll > 0 else None
        out["theta_d_pos_mean10_n"] = log.cols("theta_d_pos")[m10].mean(axis=0).tolist()
    else:
        out["lambda_hat_mean10"] = out["collective_hat_mean10"] = None
        out["pattern_hat_mean10"] = out["theta_d_pos_mean10_n"] = None
    out["lambda_err_max_after_5s"] = None
    if adaptive and last_event_s is not None:
        m = t >= last_event_s + LAMBDA_SETTLE_WINDOW_S
        if np.any(m):
            err_l = np.abs(log.cols("lambda_hat", rotors) - log.cols("lambda_true", rotors))[m]
            out["lambda_err_max_after_5s"] = err_l.max(axis=0).tolist()
    return out


def event_deviation(log, ref_log, t_from: float | None) -> float | None:
    """Peak of ``|e(t) - e_ref(t)|`` after ``t_from``: the position error the events caused.

    ``ref_log`` is the same flight (same seed, controller, reference) without
    the events; the difference of the two error histories removes what the
    manoeuvre itself costs.  Compared on the common time stamps; a flight
    that crashed ends the comparison at its last row.  None without events.
    """
    if t_from is None or len(log.t) == 0 or len(ref_log.t) == 0:
        return None
    n = min(len(log.t), len(ref_log.t))
    if not np.allclose(log.t[:n], ref_log.t[:n]):
        raise ValueError("event_deviation: the two logs have different time stamps")
    d = np.linalg.norm(_position_error(log)[:n] - _position_error(ref_log)[:n], axis=1)
    m = log.t[:n] >= t_from
    return float(d[m].max()) if np.any(m) else None


def settle_time(t: np.ndarray, err: np.ndarray, t_ref: float, band: float) -> float | None:
    """Time after ``t_ref`` from which ``err`` stays within ``band`` to the end (None if never)."""
    mask = t >= t_ref
    if not np.any(mask):
        return None
    tt = t[mask]
    ee = err[mask]
    outside = np.nonzero(ee >= band)[0]
    if len(outside) == 0:
        return 0.0
    last = outside[-1]
    if last == len(ee) - 1:
        return None
    return float(tt[last + 1] - t_ref)


def step_response(t: np.ndarray, y: np.ndarray, t_step: float, y0: float, y1: float,
                  band_frac: float = 0.02) -> dict:
    """Overshoot (fraction of the step) and 2 % settling time of a step from y0 to y1 at t_step."""
    mask = t >= t_step
    tt = t[mask] - t_step
    yy = (y[mask] - y0) / (y1 - y0)
    overshoot = max(0.0, float(yy.max() - 1.0))
    err = np.abs(yy - 1.0)
    s = settle_time(tt, err, 0.0, band_frac)
    rise = tt[np.argmax(yy >= 0.9)] if np.any(yy >= 0.9) else None
    return {"overshoot_frac": overshoot, "settle_2pct_s": s, "rise_90pct_s": float(rise) if rise is not None else None}


#: Complete-loss outcome bars (docs/ROTOR_LOSS.md): touchdown no faster and no more tilted than this ...
TOUCHDOWN_SPEED_OK_M_S = 1.5
TOUCHDOWN_TILT_OK_DEG = 30.0
#: ... or the position held within this distance of where the rotor was lost.
HOLD_OK_M = 1.0
LOST_EFFICIENCY = 1e-6


def rotor_loss_metrics(log, est, ground_z_m: float = 0.0, loss_t_s: float | None = None) -> dict:
    """Detection and outcome of a complete rotor loss (efficiency 0) in ``log``; ``est``: the final estimates.

    ``rotor_loss_t_s``: first row with a rotor at efficiency 0 (None: no loss);
    ``rotor_loss_events``: the controller's count of detections (every one is
    false when there was no loss); ``detection_delay_s``: detection time minus
    loss time.  Touchdown: the first row after the loss at the ground, with the
    downward speed and tilt (angle of body z from the vertical) of the row
    before it; ``hold_err_m``: (no touchdown) the largest distance from the
    position at the loss.  ``rotor_loss_severity`` = min(max(v/1.5 m/s,
    tilt/30°), hold/1 m): a flight that did not crash survived the loss when it
    is ≤ 1.  ``loss_t_s`` (on the log's clock) overrides the loss time read from
    the rows (a log with coarse rows: the event time itself).
    """
    out = {"rotor_loss_events": int(est.rotor_loss_events), "rotor_lost": int(est.rotor_lost),
           "failure_mode": bool(est.failure_mode), "rotor_loss_t_s": None, "detection_delay_s": None,
           "touchdown_t_s": None, "touchdown_speed_m_s": None, "touchdown_tilt_deg": None,
           "hold_err_m": None, "rotor_loss_severity": None}
    t = log.t
    if len(t) == 0:
        return out
    lam = log.cols("lambda_true", getattr(log, "rotors", ROTORS))
    lost = np.nonzero(lam.min(axis=1) <= LOST_EFFICIENCY)[0]
    if len(lost) == 0:
        return out
    i0 = int(lost[0])
    t_loss = float(t[i0]) if loss_t_s is None else float(loss_t_s)
    out["rotor_loss_t_s"] = t_loss
    if est.rotor_loss_t_s is not None and est.rotor_loss_t_s >= t_loss - 1e-9:
        out["detection_delay_s"] = float(est.rotor_loss_t_s - t_loss)
    z = log.col("pos_d")
    tilt = np.degrees(np.arccos(np.clip(np.cos(log.col("roll")) * np.cos(log.col("pitch")), -1.0, 1.0)))
    ground = np.nonzero(z[i0:] >= ground_z_m - 1e-6)[0]
    if len(ground):
        j = i0 + int(ground[0])
        k = max(j - 1, i0)
        out["touchdown_t_s"] = float(t[j])
        out["touchdown_speed_m_s"] = float(max(log.col("vel_d")[k], 0.0))
        out["touchdown_tilt_deg"] = float(tilt[k])
        out["rotor_loss_severity"] = max(out["touchdown_speed_m_s"] / TOUCHDOWN_SPEED_OK_M_S,
                                         out["touchdown_tilt_deg"] / TOUCHDOWN_TILT_OK_DEG)
    else:
        pos = log.cols("pos")
        out["hold_err_m"] = float(np.linalg.norm(pos[i0:] - pos[i0], axis=1).max())
        out["rotor_loss_severity"] = out["hold_err_m"] / HOLD_OK_M
    return out
