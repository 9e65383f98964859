"""A flight of real PX4 on the plant with PX4's own controllers (no companion).

:func:`fly_px4`: the simulator listens on ``4560 + N``, PX4 SITL instance
``N`` boots on it (``none_iris`` + the vehicle's ``PX4_PARAM_*``), a MAVLink
client on PX4's offboard port arms it and sends ``MAV_CMD_NAV_TAKEOFF``
(altitude ``MIS_TAKEOFF_ALT``, set to the scenario's hover altitude), PX4's
position controller holds the hover while the scenario timeline plays, then
everything started is ended by PID. Reported: the hover error from the
plant's truth (after ``settle_s``), EKF2's innovation test ratios
(``ESTIMATOR_STATUS``) and ``ekf2 status`` from PX4's shell, the lockstep
real-time factor.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np

from .airframe import VISION_EVERY, estimator_params, px4_env
from .px4 import Px4Link, Px4Process, ekf2_summary, find_px4, free_instance
from .simulator import HilError, HilOptions, from_scenario

DEFAULT_SETTLE_S = 10.0
"""Take-off climb + settling excluded from the hover error (s after the take-off command)."""
ARM_TIMEOUT_S = 90.0
HEARTBEAT_TIMEOUT_S = 60.0


def _hover_alt(scenario) -> float:
    ref = scenario.reference
    pos = getattr(ref, "position_ned_m", None)
    if pos is not None and pos[2] < -0.5:
        return -float(pos[2])
    if scenario.initial.position_ned_m[2] < -0.5:
        return -float(scenario.initial.position_ned_m[2])
    return 2.5


def simulator_thread(sim, errors: list) -> threading.Thread:
    """A daemon thread (not started) running ``sim.run()``; a failure is appended to ``errors``
    as one :class:`HilError` (for the caller to report as one line)."""

    def serve():
        try:
            sim.run()
        except HilError as exc:
            errors.append(exc)
        except Exception as exc:  # noqa: BLE001 - reported as one line by the caller
            errors.append(HilError(f"simulator failed: {type(exc).__name__}: {exc}"))

    return threading.Thread(target=serve, name="px4-hil", daemon=True)


def fly_px4(scenario, *, vehicle=None, px4_dir=None, speed: float | None = None, hover_s: float | None = None,
            settle_s: float = DEFAULT_SETTLE_S, noise=None, seed: int | None = None, log_path: str | None = None,
            px4_log_path: str | None = None, px4_workdir: str | None = None, inject_url: str | None = None,
            timeline_delay_s: float | None = None, connect_timeout_s: float = 60.0, estimator: str = "gps",
            say=None) -> dict:
    """Fly ``scenario`` with PX4's own controllers on the plant; a summary dict (see module docstring).
    ``estimator``: what EKF2 fuses for position (:func:`~.airframe.estimator_params`)."""
    say = say or (lambda text: None)
    est_params = estimator_params(estimator, noise)     # ValueError: unknown source
    build = find_px4(px4_dir)
    veh = vehicle if vehicle is not None else scenario.vehicle
    alt = _hover_alt(scenario)
    delay = timeline_delay_s if timeline_delay_s is not None else (
        0.0 if scenario.initial.on_ground else settle_s)
    hover = float(hover_s) if hover_s is not None else float(scenario.duration_s)
    instance = free_instance()
    opt = HilOptions(port=4560 + instance, speed=speed, log_path=log_path, inject_url=inject_url,
                     timeline_start="arm", timeline_delay_s=delay, connect_timeout_s=connect_timeout_s,
                     vision_every=VISION_EVERY if estimator == "vision" else 0)
    sim = from_scenario(scenario, vehicle=veh, seed=seed, noise=noise, options=opt, log=say)
    sim.listen()
    env = px4_env(veh, est_params)
    env["PX4_PARAM_MIS_TAKEOFF_ALT"] = f"{alt:g}"
    px4 = Px4Process(build, instance=instance, env=env, log_path=px4_log_path, workdir=px4_workdir)
    errors: list = []
    thread = simulator_thread(sim, errors)
    link = None
    result: dict = {"scenario": scenario.name, "px4_build": str(build), "px4_instance": instance,
                    "takeoff_alt_m": alt}
    try:
        thread.start()
        px4.start()
        say(f"PX4 instance {instance} started (pid {px4.proc.pid}), simulator on 127.0.0.1:{opt.port}")
        link = Px4Link(px4.offboard_port)
        _wait(lambda: link.pump(0.2) or link.target is not None, max(connect_timeout_s, HEARTBEAT_TIMEOUT_S),
              px4, sim, errors,
              "no PX4 heartbeat on its offboard port")
        link.heartbeat()
        M = link.M
        link.set_interval(M.MAVLINK_MSG_ID_ESTIMATOR_STATUS, 10.0)
        link.set_interval(M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 50.0)
        # arm when PX4's preflight checks pass (it refuses until EKF2 has aligned and has GPS)
        wall_arm0 = time.monotonic()
        armed = False
        last_hb = 0.0
        while not armed:
            _check(px4, sim, errors)
            if time.monotonic() - wall_arm0 > ARM_TIMEOUT_S:
                reasons = "; ".join(t.strip() for t in dict.fromkeys(link.texts[-5:]))
                raise HilError(f"PX4 refused to arm for {ARM_TIMEOUT_S:g} s: {reasons or 'no reason given'}")
            if time.monotonic() - last_hb > 1.0:
                link.heartbeat()
                last_hb = time.monotonic()
            res = link.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, timeout_s=1.0)
            if res == M.MAV_RESULT_ACCEPTED:
                armed = True
            else:
                link.pump(0.5)
        t_arm = sim.t_s
        res = link.command(M.MAV_CMD_NAV_TAKEOFF, math.nan, 0.0, 0.0, math.nan, math.nan, math.nan, math.nan)
        if res != M.MAV_RESULT_ACCEPTED:
            raise HilError(f"PX4 refused NAV_TAKEOFF (result {res})")
        t_to = sim.t_s
        say(f"armed at t={t_arm:.2f} s, take-off to {alt:g} m commanded at t={t_to:.2f} s")
        # the takeoff point (truth) is where PX4's hover setpoint sits horizontally
        start_ne = (float(sim.plant.x[0]), float(sim.plant.x[1]))
        end_t = t_to + max(hover, settle_s + 1.0) + (delay if scenario.events else 0.0)
        ekf_mid = None
        while sim.t_s < end_t:
            _check(px4, sim, errors)
            link.pump(0.2)
            if time.monotonic() - last_hb > 1.0:
                link.heartbeat()
                last_hb = time.monotonic()
            if ekf_mid is None and sim.t_s > t_to + settle_s:
                ekf_mid = px4.shell("ekf2", "status")
        ekf_end = px4.shell("ekf2", "status")
        link.pump(0.2)
        # --- metrics from the plant's truth
        tr = np.array([(t, n, e, d) for (t, n, e, d, _a) in list(sim.trace)])
        win = tr[tr[:, 0] >= t_to + settle_s]
        target = np.array([start_ne[0], start_ne[1], -alt])
        err = win[:, 1:4] - target if len(win) else np.zeros((0, 3))
        e3 = np.linalg.norm(err, axis=1) if len(err) else np.zeros(0)
        eh = np.linalg.norm(err[:, :2], axis=1) if len(err) else np.zeros(0)
        result.update({
            "armed_at_s": round(t_arm, 3), "takeoff_at_s": round(t_to, 3),
            "hover_window_s": round(float(win[-1, 0] - win[0, 0]), 2) if len(win) else 0.0,
            "hover_err_peak_m": round(float(e3.max()), 4) if len(e3) else None,
            "hover_err_rms_m": round(float(np.sqrt(np.mean(e3 ** 2))), 4) if len(e3) else None,
            "hover_err_horiz_peak_m": round(float(eh.max()), 4) if len(eh) else None,
            "hover_err_vert_peak_m": round(float(np.abs(err[:, 2]).max()), 4) if len(err) else None,
            "hover_mean_offset_ned_m": [round(float(v), 4) for v in err.mean(axis=0)] if len(err) else None,
            "ekf2_estimator_status": ekf2_summary([m for m in link.estimator]),
            "ekf2_status_after_settle": ekf_mid,
            "ekf2_status_end": ekf_end,
            "px4_statustext": list(dict.fromkeys(link.texts))[-20:],
        })
        result["ekf_vs_truth"] = _ekf_vs_truth(link.local_pos, tr, t_to + settle_s)
        result["event_peaks"] = _event_peaks(scenario.events, sim, tr, target)
    finally:
        if link is not None:
            link.close()
        rc = px4.stop()
        sim.stop()
        thread.join(30.0)
        sim.close()
        result["px4_exit_status"] = rc
        result["simulator"] = sim.summary()
        px4.cleanup()   # a temporary work directory only; --px4-workdir is kept (ULog in rootfs/log/)
    if errors:
        raise errors[0]
    return result


def _event_peaks(events, sim, trace, target) -> list:
    """Peak truth position error from each scenario event to the next (or the end)."""
    if sim.timeline_start_s is None or not len(trace):
        return []
    origin = sim.timeline_origin_s
    out = []
    times = [e.t_s for e in events] + [math.inf]
    for ev, t_next in zip(events, times[1:]):
        sel = (trace[:, 0] >= origin + ev.t_s) & (trace[:, 0] < origin + t_next)
        if sel.any():
            e = np.linalg.norm(trace[sel, 1:4] - target, axis=1)
            out.append({"t_s": ev.t_s, "type": ev.type, "peak_m": round(float(e.max()), 4),
                        "rms_m": round(float(np.sqrt(np.mean(e ** 2))), 4)})
    return out


def _ekf_vs_truth(local_pos, trace, t_from: float) -> dict:
    """PX4's LOCAL_POSITION_NED (EKF2) against the plant's truth at the same time (PX4 time = t + 4 ms)."""
    if not local_pos or not len(trace):
        return {}
    lp = np.array(local_pos, dtype=float)
    t_px4 = lp[:, 0] * 1e-3 - 0.004
    keep = t_px4 >= t_from
    if not keep.any():
        return {}
    lp, t_px4 = lp[keep], t_px4[keep]
    idx = np.clip(np.searchsorted(trace[:, 0], t_px4), 0, len(trace) - 1)
    diff = lp[:, 1:4] - trace[idx, 1:4]
    # EKF2's local origin is its first GPS fix (GPS error at that instant included): report the
    # constant offset and the variation about it separately
    mean = diff.mean(axis=0)
    dev = np.linalg.norm(diff - mean, axis=1)
    return {"n": int(len(diff)), "mean_offset_ned_m": [round(float(v), 4) for v in mean],
            "deviation_rms_m": round(float(np.sqrt(np.mean(dev ** 2))), 4),
            "deviation_peak_m": round(float(dev.max()), 4)}


def _check(px4, sim, errors) -> None:
    if errors:
        raise errors[0]
    if not px4.alive():
        raise HilError(f"PX4 exited (status {px4.proc.returncode}); its log ends: "
                       + px4.log_tail(3).replace("\n", " | "))


def _wait(pred, timeout_s, px4, sim, errors, what: str) -> None:
    end = time.monotonic() + timeout_s
    while not pred():
        _check(px4, sim, errors)
        if time.monotonic() > end:
            raise HilError(f"{what} within {timeout_s:g} s; PX4 log ends: " + px4.log_tail(3).replace("\n", " | "))
