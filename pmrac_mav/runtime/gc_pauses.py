"""Garbage-collector pauses of a real-time process: measured, and kept short.

A flight process (the companion, the plant beside real PX4) holds a large heap of long-lived
objects after start-up (numba's compiled kernels, cyclonedds and pymavlink types, numpy): a full
collection walks all of it — 20–30 ms on an idle 2-core machine, more when it is loaded — while
the 100–500 Hz loop waits.  :func:`freeze_heap` collects once and moves every object alive after
start-up into the permanent generation (:func:`gc.freeze`, the standard library's tool for
exactly this), so later collections walk only what the flight allocates.  :class:`GcPauses`
times every collection (``gc.callbacks``) for the run's statistics.
"""

from __future__ import annotations

import gc
import time


def freeze_heap() -> int:
    """Collect, then freeze what is alive (start-up objects); the number of objects frozen."""
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()


class GcPauses:
    """Count and time the collections of this process from :meth:`install` to :meth:`remove`."""

    def __init__(self) -> None:
        self.count = [0, 0, 0]
        self.max_ms = 0.0
        self.total_ms = 0.0
        self._t0 = None

    def _callback(self, phase: str, info: dict) -> None:
        if phase == "start":
            self._t0 = time.perf_counter()
        elif self._t0 is not None:
            ms = (time.perf_counter() - self._t0) * 1e3
            self._t0 = None
            self.count[min(int(info.get("generation", 0)), 2)] += 1
            self.total_ms += ms
            self.max_ms = max(self.max_ms, ms)

    def install(self) -> "GcPauses":
        gc.callbacks.append(self._callback)
        return self

    def remove(self) -> None:
        if self._callback in gc.callbacks:
            gc.callbacks.remove(self._callback)

    def as_dict(self) -> dict:
        return {"collections_by_generation": list(self.count), "pause_max_ms": round(self.max_ms, 3),
                "pause_total_ms": round(self.total_ms, 3), "frozen_objects": gc.get_freeze_count()}
