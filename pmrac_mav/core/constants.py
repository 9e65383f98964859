"""Physical constants, one source for the controller, the models and the simulators."""

from __future__ import annotations

G = 9.80665
"""Standard gravity (m/s²), DESIGN §1; NED, so gravity is ``+G e3``."""
