"""Evaluate a scenario's event timeline at a time (INTERFACES §3).

The meaning of each event type is defined here, once: the timeline player
(:mod:`sitl.timeline`, used by the in-process simulator and the MAVLink
SITL) and the companion's live fault/wind injection
(:mod:`pmrac_mav.runtime.inject`) both evaluate the same functions, so a
scenario means the same thing everywhere.  The event classes and their
validation are the schema, in :mod:`pmrac_mav.config.scenario`; the
semantics are documented in its module docstring.

Every function takes the events sorted by ``t_s`` (as a loaded scenario
holds them) and ignores the ones after ``t``.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

if TYPE_CHECKING:
    from ..config.scenario import GustEvent


def efficiencies_at(events, t: float, n_rotors: int = 4) -> np.ndarray:
    """True rotor efficiencies lambda (0-based array) at time ``t`` from a sorted timeline."""
    start = np.ones(n_rotors)
    target = np.ones(n_rotors)
    t0 = np.zeros(n_rotors)
    ramp = np.zeros(n_rotors)
    off = np.zeros(n_rotors, dtype=bool)

    def value(i: int, tau: float) -> float:
        if ramp[i] <= 0.0 or tau >= t0[i] + ramp[i]:
            return float(target[i])
        return float(start[i] + (target[i] - start[i]) * (tau - t0[i]) / ramp[i])

    for ev in events:
        if ev.t_s > t:
            break
        if ev.type == "rotor":
            i = ev.motor - 1
            start[i] = value(i, ev.t_s)
            target[i], t0[i], ramp[i] = ev.efficiency, ev.t_s, ev.ramp_s
        elif ev.type == "motor_off":
            off[ev.motor - 1] = True
        elif ev.type == "motor_on":
            off[ev.motor - 1] = False
    lam = np.array([value(i, t) for i in range(n_rotors)])
    lam[off] = 0.0
    return lam


class WindState(NamedTuple):
    mean_ned_m_s: np.ndarray      # mean wind (ramped), NED, m/s
    gust_ned_m_s: np.ndarray      # sum of active (1 - cos) gusts, NED, m/s
    turbulence_m_s: float         # turbulence intensity, 1-sigma per axis
    turbulence_tau_s: float       # turbulence correlation time


def gust_ned(event: GustEvent, t: float) -> np.ndarray:
    """Velocity of a (1 - cos) gust at time ``t`` (zero outside it)."""
    tau = t - event.t_s
    if tau < 0.0 or tau > event.duration_s:
        return np.zeros(3)
    shape = 0.5 * (1.0 - math.cos(2.0 * math.pi * tau / event.duration_s))
    return np.array(event.amplitude_ned_m_s, dtype=float) * shape


def wind_at(events, t: float) -> WindState:
    """Deterministic wind state at time ``t`` (the stochastic turbulence is the simulator's)."""
    start = np.zeros(3)
    target = np.zeros(3)
    t0, ramp = 0.0, 0.0
    turb, tau = 0.0, 2.0
    gust = np.zeros(3)

    def mean(x: float) -> np.ndarray:
        if ramp <= 0.0 or x >= t0 + ramp:
            return target.copy()
        return start + (target - start) * ((x - t0) / ramp)

    for ev in events:
        if ev.t_s > t:
            break
        if ev.type == "wind":
            start = mean(ev.t_s)
            target = ev.mean_ned
            t0, ramp = ev.t_s, ev.ramp_s
            turb, tau = ev.turbulence_m_s, ev.turbulence_tau_s
        elif ev.type == "gust":
            gust = gust + gust_ned(ev, t)
    return WindState(mean(t), gust, float(turb), float(tau))


def payload_at(events, t: float) -> tuple[float, np.ndarray]:
    """(payload mass kg, payload principal inertia kg m^2) attached at time ``t``."""
    mass, inertia = 0.0, np.zeros(3)
    for ev in events:
        if ev.t_s > t:
            break
        if ev.type == "payload":
            mass, inertia = ev.mass_kg, np.array(ev.inertia_kg_m2, dtype=float)
    return mass, inertia
