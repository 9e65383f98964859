"""Play a scenario's event timeline on a :class:`~sitl.plant.Plant` (INTERFACES §3).

One player serves the in-process simulator and the MAVLink SITL (which plays
it on its own clock), so a scenario means the same thing in both.  The
meaning of each event is defined once, by the timeline functions of
:mod:`pmrac_mav.model.timeline` (``efficiencies_at``, ``wind_at``,
``payload_at``); the player only decides *when* to re-evaluate them: at each
event and, while a ramp is running, at every call.
"""

from __future__ import annotations

import numpy as np

from pmrac_mav.model.timeline import efficiencies_at, payload_at, wind_at


class TimelinePlayer:
    """Apply events with ``t_s <= t`` to a plant; call :meth:`apply` once per control tick."""

    def __init__(self, events, vehicle):
        self.events = tuple(sorted(events, key=lambda e: e.t_s))
        self.vehicle = vehicle          # the nominal vehicle (payload adds to it)
        self._next = 0
        self._ramp_until = -np.inf
        self.applied: list = []         # events applied so far, in order

    @property
    def first_event_s(self) -> float | None:
        return self.events[0].t_s if self.events else None

    @property
    def last_event_s(self) -> float | None:
        return self.events[-1].t_s if self.events else None

    def ramping(self, t: float) -> bool:
        """True while an event's ramp is still running at ``t`` (re-apply every tick)."""
        return t <= self._ramp_until + 1e-9

    @property
    def done(self) -> bool:
        return self._next >= len(self.events)

    def apply(self, plant, t: float) -> list:
        """Bring the plant's faults, wind and payload to their values at ``t``; returns new events."""
        new = []
        # an event is due within 1e-9 s of its time; it is then evaluated at its own time at the
        # earliest (the timeline functions compare t_s <= t exactly: a clock 1e-12 s short of the
        # event would otherwise apply the event and evaluate it as not yet happened, for good)
        t_eval = t
        while self._next < len(self.events) and self.events[self._next].t_s <= t + 1e-9:
            ev = self.events[self._next]
            self._next += 1
            new.append(ev)
            t_eval = max(t_eval, ev.t_s)
            ramp = getattr(ev, "ramp_s", 0.0) or 0.0
            self._ramp_until = max(self._ramp_until, ev.t_s + ramp)
            if ev.type == "gust":
                plant.add_gust(ev.amplitude_ned_m_s, ev.t_s, ev.duration_s)
            elif ev.type == "payload":
                mass, inertia = payload_at(self.events[:self._next], t_eval)
                j = np.asarray(self.vehicle.inertia_kg_m2, dtype=float) + inertia
                plant.set_mass(self.vehicle.mass_kg + mass, j)
        if new or t <= self._ramp_until + 1e-9:
            done = self.events[:self._next]
            lam = efficiencies_at(done, t_eval, len(plant.efficiency))
            for i, v in enumerate(lam):
                if plant.efficiency[i] != v:
                    plant.set_efficiency(i, float(min(max(v, 0.0), 1.0)))
            if any(e.type == "wind" for e in new) or t <= self._ramp_until + 1e-9:
                ws = wind_at(done, t_eval)
                plant.set_wind(ws.mean_ned_m_s, ws.turbulence_m_s, ws.turbulence_tau_s)
        self.applied.extend(new)
        return new
