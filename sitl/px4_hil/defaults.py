"""Ports and addresses of the simulator API path (no heavy imports: the CLI parser reads them)."""

DEFAULT_PORT = 4560
"""TCP port PX4 instance 0 connects to (PX4 instance N: 4560 + N)."""
DEFAULT_INJECT_URL = "udpout:127.0.0.1:14570"
"""The plant's own injection port (SIM_* parameters, INJECT_FAILURE), apart from PX4's MAVLink ports."""
ESTIMATOR_SOURCES = ("gps", "gps-matched", "vision")
"""What PX4's EKF2 fuses for position on the plant (``sitl.px4_hil.airframe.estimator_params``)."""
