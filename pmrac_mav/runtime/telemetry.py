"""The companion's gate for autopilot samples: value checks and the autopilot clock.

:class:`SampleGate` decides, for each attitude or position sample, whether the
flight logic may use it:

- values: non-finite -> ``rejected_nonfinite``; a quaternion norm off by more
  than 0.1, body rates, positions or velocities beyond the configured limits ->
  ``rejected_range``. A rejected sample moves nothing (neither the clock nor the
  staleness timers): a stream of NaN frames cannot keep stale telemetry "fresh"
  or move the clock.
- time: newer than the last accepted sample of its kind -> accepted; at most
  :data:`CLOCK_JUMP_S` older -> a duplicate or reordered datagram (``att_old`` /
  ``pos_old``); more than that -> an outlier (``time_outliers``, dropped) unless
  it is the ``clock_reset_samples``-th consecutive, mutually increasing such
  sample: then the autopilot's clock was reset (a reboot, ``time_resets``) and
  both clocks start over.
"""

from __future__ import annotations

import math
from typing import Callable

from ..core.step import QUAT_NORM_TOL

CLOCK_JUMP_S = 1.0
"""A sample this far behind the last accepted one is not a reordering: an outlier or a clock reset."""

NEW, INVALID, OLD, OUTLIER, RESET = "new", "invalid", "old", "outlier", "reset"


class _ClockEvidence:
    """Samples more than :data:`CLOCK_JUMP_S` behind the last accepted one, in a row."""

    __slots__ = ("times",)

    def __init__(self):
        self.times: list[float] = []

    def add(self, t: float) -> int:
        """Count ``t`` as evidence; the chain restarts if it is not newer than the previous one."""
        if self.times and t <= self.times[-1]:
            self.times = []
        self.times.append(t)
        return len(self.times)

    def clear(self) -> None:
        if self.times:
            self.times = []


class SampleGate:
    """Checks samples and keeps the autopilot clock (module docstring).

    ``cfg``: a :class:`~pmrac_mav.runtime.config.RuntimeConfig`; ``counters``: a Counter;
    ``warn(kind, text, wall)``: a rate-limited warning; ``say(text)``: an event line.
    """

    def __init__(self, cfg, counters, warn: Callable, say: Callable):
        self.cfg = cfg
        self.counters = counters
        self.warn = warn
        self.say = say
        self.t_att: float | None = None   # last accepted attitude sample (autopilot time, s)
        self.t_pos: float | None = None
        self._att = _ClockEvidence()
        self._pos = _ClockEvidence()

    def attitude(self, q, omega, t: float, wall: float) -> str:
        """NEW (``t_att`` is now ``t``), RESET (the clocks restarted at ``t``), INVALID, OLD or OUTLIER."""
        q1, q2, q3, q4 = q
        w1, w2, w3 = omega
        if not math.isfinite(q1 + q2 + q3 + q4 + w1 + w2 + w3):  # NaN/inf propagate through the sum
            return self._reject("rejected_nonfinite")
        n = math.sqrt(q1 * q1 + q2 * q2 + q3 * q3 + q4 * q4)
        lim = self.cfg.max_rate_rad_s
        if abs(n - 1.0) > QUAT_NORM_TOL or abs(w1) > lim or abs(w2) > lim or abs(w3) > lim:
            return self._reject("rejected_range")
        verdict = self._clock(t, self.t_att, self._att, "att", wall)
        if verdict in (NEW, RESET):
            self.t_att = t
        return verdict

    def position(self, pos, vel, t: float, wall: float) -> str:
        """As :meth:`attitude`, for a position sample (``t_pos``)."""
        if not math.isfinite(sum(pos) + sum(vel)):
            return self._reject("rejected_nonfinite")
        lim_p, lim_v = self.cfg.max_pos_m, self.cfg.max_vel_m_s
        if any(abs(c) > lim_p for c in pos) or any(abs(c) > lim_v for c in vel):
            return self._reject("rejected_range")
        verdict = self._clock(t, self.t_pos, self._pos, "pos", wall)
        if verdict in (NEW, RESET):
            self.t_pos = t
        return verdict

    def _reject(self, counter: str) -> str:
        """Count a rejected sample under ``counter``; the verdict is :data:`INVALID`."""
        self.counters[counter] += 1
        return INVALID

    def _clock(self, t: float, last: float | None, evidence: _ClockEvidence, what: str, wall: float) -> str:
        if last is None or t > last:
            evidence.clear()
            return NEW
        if t > last - CLOCK_JUMP_S:
            self.counters[f"{what}_old"] += 1
            return OLD
        n = evidence.add(t)
        if n < self.cfg.clock_reset_samples:
            self.counters["time_outliers"] += 1
            self.warn("time_outlier", f"dropped {what} sample {last - t:.1f} s behind the autopilot clock", wall)
            return OUTLIER
        self.counters["time_resets"] += 1
        self.say(f"warning: autopilot time jumped back {last - t:.1f} s for {n} samples in a row (reboot?)")
        self.t_att = self.t_pos = None
        self._att.clear()
        self._pos.clear()
        return RESET
