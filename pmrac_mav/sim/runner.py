"""In-process closed loop: the SITL plant and the controller in one process, no network.

Physics runs at the scenario's physics rate; the inner controller loop
(attitude + rate + allocation) at ``controller_rates.inner_hz`` on the
attitude/rate sensor outputs visible at its tick; the outer (position) loop
at ``outer_hz`` on the position/velocity outputs; events are applied on the
scenario timeline.  Between ticks the last thrust command is held (zero-order
hold), exactly as an autopilot holds the last actuator set point.

The truth is logged at the outer rate; metrics (INTERFACES §5) come from the
true position against the reference.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from ..config.controller import ControllerConfig, load_controller_config
from ..config.scenario import ScenarioConfig
from ..controller import Controller
from ..core import layout as L
from .log import LOG_COLUMNS, FlightLog
from .metrics import flight_metrics

DEFAULT_LOG_EVERY_OUTER = 1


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


def hover_thrust_n(vehicle) -> float:
    return vehicle.mass_kg * 9.80665 / vehicle.n_rotors


def simulate(scenario: ScenarioConfig, architecture: str = "baseline",
             controller_config: ControllerConfig | None = None, *,
             duration_s: float | None = None) -> SimResult:
    """Fly ``scenario`` with the given controller architecture; never raises on a crash."""
    from sitl.plant import Plant
    from sitl.timeline import TimelinePlayer

    if controller_config is None:
        controller_config = load_controller_config(scenario.controller_path)
    vehicle = scenario.vehicle
    duration = scenario.duration_s if duration_s is None else float(duration_s)
    ini = scenario.initial
    yaw0 = math.radians(ini.yaw_deg)
    plant = Plant(vehicle, physics_rate_hz=scenario.physics_rate_hz, sensors=scenario.sensors,
                  seed=scenario.seed, initial_pos_ned=ini.position_ned_m, initial_yaw_rad=yaw0)
    if not ini.on_ground:
        plant.reset(ini.position_ned_m, yaw0, vel_ned_m_s=ini.velocity_ned_m_s,
                    motor_thrust_n=np.full(4, hover_thrust_n(vehicle)))
    ctrl = Controller(vehicle, controller_config, architecture)
    if not ini.on_ground:
        # an airborne start: the controller takes over a vehicle already in hover
        ctrl.S[L.S_U:L.S_U + 4] = hover_thrust_n(vehicle)
        ctrl.S[L.S_SLAG:L.S_SLAG + 4] = hover_thrust_n(vehicle)
    traj = scenario.trajectory()
    timeline = TimelinePlayer(scenario.events, vehicle)

    n_inner = scenario.inner_decimation          # physics steps per inner tick
    outer_every = scenario.outer_decimation // n_inner  # inner ticks per outer tick
    dt_inner = n_inner * plant.dt_s
    n_ticks = int(round(duration / dt_inner))
    n_log = n_ticks // outer_every + 1
    log = FlightLog.allocate(n_log, meta={
        "scenario": scenario.name, "controller": architecture, "seed": scenario.seed,
        "vehicle": vehicle.name, "physics_rate_hz": scenario.physics_rate_hz,
        "inner_hz": 1.0 / dt_inner, "outer_hz": 1.0 / (dt_inner * outer_every),
    })
    crash = scenario.crash
    max_tilt = math.radians(crash.max_tilt_deg)
    ref = np.zeros(10)
    sat_ticks = 0
    airborne_ticks = 0
    u = ctrl.S[L.S_U:L.S_U + 4]     # view: the command the controller holds
    t0 = time.perf_counter()
    k_log = 0
    for k in range(n_ticks + 1):
        t = k * dt_inner
        timeline.apply(plant, t)
        m = plant.measure()
        ctrl.set_landed(plant.resting)
        if k % outer_every == 0:
            p, v, a, yaw = traj.at(t)
            ctrl.set_reference(p, v, a, yaw)
            ctrl.update_outer(t, m.pos_ned_m, m.vel_ned_m_s, m.q_wxyz)
            ref[0:3] = p
            reason = plant.check_crash(p, max_tilt_rad=max_tilt, max_pos_err_m=crash.max_pos_err_m,
                                       max_touchdown_speed_m_s=crash.max_touchdown_speed_m_s)
            log.record(k_log, t, plant, ctrl, p, plant.wind.wind_ned)
            k_log += 1
            if reason is not None:
                break
        ctrl.update_inner(t, m.q_wxyz, m.omega_frd_rad_s)
        if not plant.resting:
            airborne_ticks += 1
            sat_ticks += int(ctrl.S[L.S_SATURATED] > 0.5)
        if k < n_ticks:
            plant.step(u, n_inner)
    wall = time.perf_counter() - t0
    log.truncate(k_log)
    metrics = flight_metrics(log, timeline.first_event_s, timeline.last_event_s,
                             adaptive=ctrl.adaptive)
    metrics["motor_saturation_frac"] = sat_ticks / airborne_ticks if airborne_ticks else 0.0
    return SimResult(scenario=scenario, architecture=architecture, log=log, metrics=metrics,
                     crashed=plant.crashed, crash_reason=plant.crash_reason, wall_s=wall,
                     events_applied=list(timeline.applied))


def result_json(res: SimResult) -> dict:
    """The INTERFACES §5 object (plus a few extra keys)."""
    out = {
        "scenario": res.scenario.name,
        "controller": res.architecture,
        "duration_s": float(res.log.t[-1]) if len(res.log) else 0.0,
        "wall_s": res.wall_s,
        "crashed": bool(res.crashed),
        "crash_reason": res.crash_reason,
    }
    out.update(res.metrics)
    out["realtime_factor"] = out["duration_s"] / res.wall_s if res.wall_s > 0 else None
    return out


__all__ = ["simulate", "SimResult", "result_json", "LOG_COLUMNS"]
