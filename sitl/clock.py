"""The SITL's two clocks (INTERFACES §2): real time and lockstep.

The vehicle loop (:class:`sitl.mavlink_vehicle.MavlinkVehicle`) owns the
simulated time; a clock only decides *how far* the simulation may advance at
a given wall-clock instant and how long the loop may sleep.

- :class:`RealTimeClock` paces simulated time by the wall clock (optionally
  scaled). If the loop falls behind by more than ``max_lag_s`` the anchor is
  moved instead of racing to catch up, so a stalled machine slows the
  simulation down rather than integrating a burst of physics at once.
- :class:`LockstepClock` advances one inner-loop sample at a time, and only
  when the controller has answered the last attitude sample (PX4/Gazebo-style
  lockstep). Before the first answer the simulation is frozen at its start
  (a controller that starts late sees exactly the same flight). If an answer
  does not come within ``timeout_s`` of wall time the clock degrades to real
  time until answers resume, so a crashed companion cannot freeze the
  vehicle (and PX4's offboard-loss failsafe then runs on simulated time).

Both are deterministic functions of their inputs; the loop passes ``wall_s``
(``time.monotonic()``) in, which keeps them testable without sleeping.
"""

from __future__ import annotations

DEFAULT_LOCKSTEP_TIMEOUT_S = 2.0
"""Wall-clock wait for a controller answer before lockstep degrades to real time.

Generous on purpose: a slow, shared CI machine can stall a process for a
large fraction of a second, and every such stall would otherwise make the run
non-deterministic."""

DEFAULT_MAX_LAG_S = 0.2
"""Real time: the most simulated time the loop catches up in one go."""

IDLE_WAIT_S = 0.05
"""Longest sleep of the vehicle loop when nothing is due (keeps it responsive)."""


class RealTimeClock:
    """Simulated time follows ``speed`` x wall time from an anchor."""

    lockstep = False

    def __init__(self, speed: float = 1.0, max_lag_s: float = DEFAULT_MAX_LAG_S):
        if not speed > 0.0:
            raise ValueError(f"speed must be > 0, got {speed}")
        self.speed = float(speed)
        self.max_lag_s = float(max_lag_s)
        self._wall0: float | None = None
        self._sim0 = 0.0

    def start(self, wall_s: float, sim_s: float) -> None:
        self._wall0, self._sim0 = wall_s, sim_s

    def target(self, wall_s: float, sim_s: float) -> float:
        """Simulated time that should have been reached at ``wall_s``."""
        if self._wall0 is None:
            self.start(wall_s, sim_s)
        tgt = self._sim0 + (wall_s - self._wall0) * self.speed
        if tgt - sim_s > self.max_lag_s:  # fell behind: re-anchor, do not race
            self.start(wall_s - self.max_lag_s / self.speed, sim_s)
            tgt = sim_s + self.max_lag_s
        return tgt

    def may_step(self, wall_s: float, sim_s: float, answered: bool) -> float | None:
        """Simulated time the loop may advance to now (answers do not matter)."""
        return self.target(wall_s, sim_s)

    def on_sample_sent(self, wall_s: float) -> None:
        pass

    def on_answer(self, wall_s: float, sim_s: float) -> None:
        pass

    def wait_s(self, wall_s: float, sim_s: float, next_due_s: float) -> float:
        """Wall time until the simulated instant ``next_due_s`` is due."""
        tgt = self.target(wall_s, sim_s)
        return max(0.0, min(IDLE_WAIT_S, (next_due_s - tgt) / self.speed))


class LockstepClock:
    """Advance one attitude sample per controller answer (with a timeout)."""

    lockstep = True

    def __init__(self, timeout_s: float = DEFAULT_LOCKSTEP_TIMEOUT_S):
        if not timeout_s > 0.0:
            raise ValueError(f"timeout_s must be > 0, got {timeout_s}")
        self.timeout_s = float(timeout_s)
        self.engaged = False          # a controller has answered at least once
        self.free_running = False     # degraded to real time after a timeout
        self.timeouts = 0             # how many times that happened
        self.answers = 0
        self._sent_wall: float | None = None
        self._rt = RealTimeClock()

    def on_sample_sent(self, wall_s: float) -> None:
        """An attitude sample went out; its answer is now awaited."""
        self._sent_wall = wall_s

    def on_answer(self, wall_s: float, sim_s: float) -> None:
        """The controller answered the awaited sample."""
        self.answers += 1
        self.engaged = True
        self.free_running = False

    def may_step(self, wall_s: float, sim_s: float, answered: bool) -> float | None:
        """Simulated time the loop may advance to now, ``None`` to wait.

        ``answered``: the last attitude sample has been answered. Lockstep
        steps are one sample long; the loop then calls :meth:`on_sample_sent`.
        """
        if answered:
            return float("inf")  # up to the next sample boundary
        if not self.engaged:
            return None  # frozen until the first controller shows up
        if not self.free_running:
            if self._sent_wall is None or wall_s - self._sent_wall < self.timeout_s:
                return None
            self.free_running = True
            self.timeouts += 1
            self._rt.start(wall_s, sim_s)
        return self._rt.target(wall_s, sim_s)

    def wait_s(self, wall_s: float, sim_s: float, next_due_s: float) -> float:
        if self.free_running:
            return self._rt.wait_s(wall_s, sim_s, next_due_s)
        if self.engaged and self._sent_wall is not None:
            return max(0.0, min(IDLE_WAIT_S, self._sent_wall + self.timeout_s - wall_s))
        return IDLE_WAIT_S
