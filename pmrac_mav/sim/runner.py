"""In-process closed loop: the SITL plant and the controller in one process, no network.

Physics runs at the scenario's physics rate; the inner controller loop
(attitude + rate + allocation) at ``controller_rates.inner_hz`` on the
attitude/rate sensor outputs visible at its tick; the outer (position) loop
at ``outer_hz`` on the position/velocity outputs; events are applied on the
scenario timeline.  Between ticks the last thrust command is held (zero-order
hold), exactly as an autopilot holds the last actuator set point.

One control tick, in order (the same order the MAVLink SITL in lockstep uses):

1. apply the timeline's events due at ``t`` (Python, between compiled chunks);
2. sample the sensors visible at ``t`` (rate hold, delay, noise);
3. outer tick: reference at ``t``, position loop, crash check, log row;
4. inner loop (attitude, rate, allocation);
5. advance the plant ``n_inner`` physics steps holding the thrusts.

Steps 2–5 run inside one compiled kernel (:func:`closed_loop`) over every
event-free stretch of ticks; it calls the same kernels as the step-by-step
objects (``Plant``, ``SensorModel``, ``Controller``), so there is one source
of the math.  The truth is logged at the outer rate; metrics (INTERFACES §5)
come from the true position against the reference.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from ..config.controller import ControllerConfig, load_controller_config
from ..config.scenario import ScenarioConfig
from ..controller import Controller
from ..core import layout as L
from ..core.constants import G
from ..core.step import inner_step, outer_step
from ..jit import kernel
from ..model.trajectory import REF_SIZE, reference_at
from .log import LOG_COLUMNS, FlightLog, log_row
from .metrics import flight_metrics, rotor_loss_metrics
from sitl.dynamics import CRASH_REASONS, PL_GROUND_Z, W_IMPACT_MAX, W_RESTING, X_POS, crash_check
from sitl.plant import Plant, advance
from sitl.sensors import M_OMEGA, M_POS, M_Q, M_VEL, MEAS_SIZE, NOISE_SIZE, sensor_latest
from sitl.timeline import TimelinePlayer

LOOP_DONE = 0
LOOP_REFILL = 1
LOOP_CRASH = 2


# The arrays :func:`closed_loop` works on, grouped by owner (numba compiles a
# namedtuple argument to a struct: field access costs nothing).
class PlantArrays(NamedTuple):
    """The :class:`~sitl.plant.Plant`'s state, parameters and disturbances."""
    x: np.ndarray
    prm: np.ndarray
    work: np.ndarray
    lam: np.ndarray
    lam_target: np.ndarray
    lam_rate: np.ndarray
    force_ext: np.ndarray
    torque_ext: np.ndarray
    accel3: np.ndarray


class WindArrays(NamedTuple):
    """The plant's :class:`~sitl.wind.WindModel`."""
    state: np.ndarray
    prm: np.ndarray
    noise: np.ndarray
    idx: np.ndarray
    wind_ned: np.ndarray


class SensorArrays(NamedTuple):
    """The plant's :class:`~sitl.sensors.SensorModel` and the measurement buffers."""
    hist_t: np.ndarray
    hist_x: np.ndarray
    hist_head: np.ndarray
    period: np.ndarray
    delay: np.ndarray
    k_last: np.ndarray
    enabled: bool
    key: np.ndarray
    sigma: np.ndarray
    bias: np.ndarray
    meas: np.ndarray
    meas_acc: np.ndarray
    noise: np.ndarray


class ControllerArrays(NamedTuple):
    """The :class:`~pmrac_mav.controller.Controller`'s ``S``/``P`` and its input buffers."""
    S: np.ndarray
    P: np.ndarray
    mix: np.ndarray
    q: np.ndarray
    w: np.ndarray
    pos: np.ndarray
    vel: np.ndarray
    ref: np.ndarray


class RunArrays(NamedTuple):
    """The reference, the crash limits and what the loop writes out."""
    traj_kind: int
    traj_prm: np.ndarray
    max_tilt: float
    max_pos_err: float
    max_touch: float
    log: np.ndarray
    log_i: np.ndarray
    counters: np.ndarray
    u_acc: np.ndarray
    out: np.ndarray


@dataclass
class SimResult:
    """What one closed-loop run produced."""

    scenario: ScenarioConfig
    architecture: str
    log: FlightLog
    metrics: dict
    crashed: bool
    crash_reason: str | None
    wall_s: float
    events_applied: list = field(default_factory=list)
    kernel_s: float = 0.0      # of wall_s, the time inside the compiled closed_loop calls
    kernel_cpu_s: float = 0.0  # the CPU time of this thread in those calls


def hover_thrust_n(vehicle) -> float:
    return vehicle.mass_kg * G / vehicle.n_rotors


@kernel
def closed_loop(k, k_end, n_ticks, n_inner, outer_every, dt_phys, pl, wd, sn, ct, run):
    """Ticks ``k .. k_end-1`` of the closed loop (steps 2–5 of the module docstring).

    ``pl``, ``wd``, ``sn``, ``ct``, ``run``: :class:`PlantArrays`,
    :class:`WindArrays`, :class:`SensorArrays`, :class:`ControllerArrays`,
    :class:`RunArrays`.

    Returns ``LOOP_DONE``, ``LOOP_REFILL`` (the wind's noise block ran low: the
    caller draws a new one and calls again from ``out[0]``), or ``LOOP_CRASH`` (crash
    code in ``out[1]``).  ``counters`` (airborne only) = [inner ticks with a rotor on a
    limit, inner ticks, ticks with a rotor at 0 N, ticks with a rotor at T_max, outer
    ticks whose force was tilt/thrust-limited, outer ticks]; ``u_acc`` = per-rotor sum
    and sum of squares of the sent thrust over the airborne inner ticks (MAX_ROTORS values each).
    """
    x, prm, work, lam, force_ext, torque_ext = pl.x, pl.prm, pl.work, pl.lam, pl.force_ext, pl.torque_ext
    wind_noise, wind_idx, wind_ned = wd.noise, wd.idx, wd.wind_ned
    meas = sn.meas
    S, P, mix, q, w, pos, vel, ref = ct.S, ct.P, ct.mix, ct.q, ct.w, ct.pos, ct.vel, ct.ref
    log, log_i, counters, u_acc, out = run.log, run.log_i, run.counters, run.u_acc, run.out
    dt_inner = n_inner * dt_phys
    nr = int(P[L.P_NROT])
    while k < k_end:
        if k < n_ticks and wind_noise.shape[0] - wind_idx[0] < n_inner:
            out[0] = k
            return LOOP_REFILL
        t = k * dt_inner
        sensor_latest(t, sn.period, sn.delay, sn.k_last, sn.enabled, sn.hist_t, sn.hist_x, sn.hist_head,
                      sn.key, sn.sigma, sn.bias, meas, sn.meas_acc, sn.noise)
        for j in range(3):
            pos[j] = meas[M_POS + j]
            vel[j] = meas[M_VEL + j]
            w[j] = meas[M_OMEGA + j]
        for j in range(4):
            q[j] = meas[M_Q + j]
        S[L.S_LANDED] = work[W_RESTING]
        if k % outer_every == 0:
            reference_at(run.traj_kind, run.traj_prm, t, ref)
            outer_step(S, P, t, pos, vel, q, ref)
            if work[W_RESTING] < 0.5:
                counters[5] += 1
                if S[L.S_TILT_LIMITED] > 0.5:
                    counters[4] += 1
            code = crash_check(x, prm, ref, run.max_tilt, run.max_pos_err, run.max_touch, work[W_IMPACT_MAX])
            work[W_IMPACT_MAX] = 0.0
            log_row(log[log_i[0]], t, x, lam, S, ref, wind_ned)
            log_i[0] += 1
            if code != 0:
                out[0] = k
                out[1] = code
                return LOOP_CRASH
        inner_step(S, P, t, q, w, mix)
        if work[W_RESTING] < 0.5:
            counters[1] += 1
            if S[L.S_SATURATED] > 0.5:
                counters[0] += 1
            lo = 0
            hi = 0
            for j in range(nr):
                uj = S[L.S_U + j]
                u_acc[j] += uj
                u_acc[L.MAX_ROTORS + j] += uj * uj
                if uj <= 0.0:
                    lo = 1
                elif uj >= P[L.P_TMAX]:
                    hi = 1
            counters[2] += lo
            counters[3] += hi
        if k < n_ticks:
            advance(x, S[L.S_U:L.S_U + nr], lam, pl.lam_target, pl.lam_rate, wd.state, wd.prm, wind_noise,
                    wind_idx[0], wind_ned, force_ext, torque_ext, prm, work, k * n_inner, dt_phys, n_inner,
                    sn.hist_t, sn.hist_x, sn.hist_head, pl.accel3)
            wind_idx[0] += n_inner
        k += 1
    out[0] = k
    return LOOP_DONE


def _event_tick(t_s: float, dt_inner: float) -> int:
    """First tick at which the timeline applies an event at ``t_s``."""
    return max(0, math.ceil((t_s - 1e-9) / dt_inner - 1e-9))


def simulate(scenario: ScenarioConfig, architecture: str = "baseline",
             controller_config: ControllerConfig | None = None, *,
             duration_s: float | None = None) -> SimResult:
    """Fly ``scenario`` with the given controller architecture; never raises on a crash."""

    if controller_config is None:
        controller_config = load_controller_config(scenario.controller_path)
    vehicle = scenario.vehicle
    duration = scenario.duration_s if duration_s is None else float(duration_s)
    if not (math.isfinite(duration) and duration > 0.0):
        raise ValueError(f"duration must be > 0 s, got {duration_s!r}")
    ini = scenario.initial
    yaw0 = math.radians(ini.yaw_deg)
    plant = Plant(vehicle, physics_rate_hz=scenario.physics_rate_hz, sensors=scenario.sensors,
                  seed=scenario.seed, initial_pos_ned=ini.position_ned_m, initial_yaw_rad=yaw0)
    ctrl = Controller(vehicle, controller_config, architecture)
    if not ini.on_ground:
        # an airborne start: the controller takes over a vehicle already in hover
        hover = np.full(vehicle.n_rotors, hover_thrust_n(vehicle))
        plant.reset(ini.position_ned_m, yaw0, vel_ned_m_s=ini.velocity_ned_m_s, motor_thrust_n=hover)
        ctrl.start_in_hover(hover)
    traj_kind, traj_prm = scenario.trajectory_params()
    timeline = TimelinePlayer(scenario.events, vehicle)

    n_inner = scenario.inner_decimation                 # physics steps per inner tick
    outer_every = scenario.outer_decimation // n_inner  # inner ticks per outer tick
    dt_inner = n_inner * plant.dt_s
    n_ticks = int(round(duration / dt_inner))
    log = FlightLog.allocate(n_ticks // outer_every + 1, meta={
        "scenario": scenario.name, "controller": architecture, "seed": scenario.seed,
        "vehicle": vehicle.name, "physics_rate_hz": scenario.physics_rate_hz,
        "inner_hz": 1.0 / dt_inner, "outer_hz": 1.0 / (dt_inner * outer_every),
    }, n_rotors=vehicle.n_rotors)
    crash = scenario.crash
    sens, wind = plant.sensors, plant.wind
    meas = (np.zeros(MEAS_SIZE), np.zeros(3), np.zeros(NOISE_SIZE))
    ctrl_bufs = (np.zeros((4, L.MAX_ROTORS)), np.zeros(4), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(REF_SIZE))
    run = RunArrays(traj_kind, traj_prm, math.radians(crash.max_tilt_deg), crash.max_pos_err_m,
                    crash.max_touchdown_speed_m_s, log.data, np.zeros(1, dtype=np.int64),
                    np.zeros(6, dtype=np.int64), np.zeros(2 * L.MAX_ROTORS), np.zeros(2, dtype=np.int64))
    log_i, counters, u_acc, out = run.log_i, run.counters, run.u_acc, run.out
    event_ticks = [_event_tick(e.t_s, dt_inner) for e in timeline.events]
    t0 = time.perf_counter()
    kernel_s = kernel_cpu_s = 0.0
    k = 0
    crash_code = 0
    while k <= n_ticks:
        timeline.apply(plant, k * dt_inner)
        ramping = timeline.ramping(k * dt_inner)
        nxt = [et for et in event_ticks if et > k]
        k_end = min(n_ticks + 1, k + 1 if ramping else (min(nxt) if nxt else n_ticks + 1))
        while True:
            wind.ensure_noise(n_inner)
            # (re)built at every call: the Python side replaces the wind's noise block when it ran low
            pl = PlantArrays(plant.x, plant.prm, plant.work, plant.lam, plant.lam_target, plant.lam_rate,
                             plant.force_ext_ned, plant.torque_ext_frd, plant.accel_frd)
            wd = WindArrays(wind.state, wind.prm, wind.noise, wind.noise_idx, wind.wind_ned)
            sn = SensorArrays(sens.hist_t, sens.hist_x, sens.hist_head, sens.period_s, sens.delay_s, sens.k_last,
                              sens.enabled, sens.key, sens.sigma12, sens.bias12, *meas)
            ct = ControllerArrays(ctrl.S, ctrl.P, *ctrl_bufs)
            tk, ck = time.perf_counter(), time.thread_time()
            status = closed_loop(k, k_end, n_ticks, n_inner, outer_every, plant.dt_s, pl, wd, sn, ct, run)
            kernel_s += time.perf_counter() - tk
            kernel_cpu_s += time.thread_time() - ck
            k = int(out[0])
            plant.step_count = min(k, n_ticks) * n_inner
            if status != LOOP_REFILL:
                break
        if status == LOOP_CRASH:
            crash_code = int(out[1])
            break
    wall = time.perf_counter() - t0
    plant.cmd[:] = ctrl.thrust_n
    plant.contact = 1 if plant.x[X_POS + 2] >= plant.prm[PL_GROUND_Z] - 1e-9 else 0
    if crash_code:
        plant.crashed = True
        plant.crash_reason = CRASH_REASONS[crash_code]
    log.truncate(int(log_i[0]))
    metrics = flight_metrics(log, timeline.first_event_s, timeline.last_event_s,
                             adaptive=ctrl.adaptive)
    n_air = int(counters[1])
    metrics["motor_saturation_frac"] = float(counters[0] / n_air) if n_air else 0.0
    metrics["sat_low_frac"] = float(counters[2] / n_air) if n_air else 0.0
    metrics["sat_high_frac"] = float(counters[3] / n_air) if n_air else 0.0
    metrics["tilt_limited_frac"] = float(counters[4] / counters[5]) if counters[5] else 0.0
    if n_air > 1:
        nr = vehicle.n_rotors
        mean_u = u_acc[:nr] / n_air
        var_u = np.maximum(u_acc[L.MAX_ROTORS:L.MAX_ROTORS + nr] / n_air - mean_u ** 2, 0.0) * n_air / (n_air - 1)
        metrics["thrust_cmd_std_n"] = float(np.mean(np.sqrt(var_u)))
    else:
        metrics["thrust_cmd_std_n"] = None
    est = ctrl.estimates()
    metrics["allocation_fallbacks"] = est.allocation_fallbacks
    if vehicle.n_rotors > 4:
        metrics["allocation_exact_steps"] = est.allocation_exact_steps
    metrics["rejected_inputs"] = est.rejected_inputs
    metrics.update(rotor_loss_metrics(log, est, plant.ground_z_m))
    return SimResult(scenario=scenario, architecture=architecture, log=log, metrics=metrics,
                     crashed=plant.crashed, crash_reason=plant.crash_reason, wall_s=wall,
                     events_applied=list(timeline.applied), kernel_s=kernel_s,
                     kernel_cpu_s=kernel_cpu_s)


def result_json(res: SimResult) -> dict:
    """The INTERFACES §5 object (plus a few extra keys)."""
    out = {
        "scenario": res.scenario.name,
        "controller": res.architecture,
        "duration_s": float(res.log.t[-1]) if len(res.log) else 0.0,
        "wall_s": res.wall_s,
        "kernel_s": res.kernel_s,
        "crashed": bool(res.crashed),
        "crash_reason": res.crash_reason,
        "crash_t_s": (float(res.log.t[-1]) if len(res.log) else 0.0) if res.crashed else None,
    }
    out.update(res.metrics)
    out["realtime_factor"] = out["duration_s"] / res.wall_s if res.wall_s > 0 else None
    ref = res.scenario.reference
    if getattr(ref, "kind", None) == "step" and len(res.log):
        # figures of merit of a step reference, on the axis with the largest step
        from .metrics import step_response

        axis = int(np.argmax(np.abs(ref.step_ned_m)))
        y0 = ref.position_ned_m[axis]
        t_step = res.scenario.reference_start_s + ref.step_t_s
        sr = step_response(res.log.t, res.log.col("pos_" + "ned"[axis]), t_step, y0, y0 + ref.step_ned_m[axis])
        out["step_response"] = {"axis": "NED"[axis], **sr}
    return out


__all__ = ["simulate", "SimResult", "result_json", "closed_loop", "LOG_COLUMNS"]
