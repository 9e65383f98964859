"""Settings of the companion process: :class:`RuntimeConfig` (TOML table ``[runtime]`` or CLI flags)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from ..config.schema import build, load_toml, param

DEFAULT_INNER_HZ = 250.0
DEFAULT_OUTER_HZ = 50.0
DEFAULT_ESTIMATES_HZ = 5.0
DEFAULT_STATE_HZ = 10.0
DEFAULT_CONNECT_TIMEOUT_S = 30.0
DEFAULT_HEARTBEAT_TIMEOUT_S = 5.0
DEFAULT_COMMAND_TIMEOUT_S = 1.0
DEFAULT_COMMAND_RETRIES = 5
DEFAULT_STREAM_BEFORE_OFFBOARD_S = 1.0
DEFAULT_ATTITUDE_TIMEOUT_S = 0.5
DEFAULT_POSITION_TIMEOUT_S = 0.5
DEFAULT_TAKEOFF_S = 4.0
DEFAULT_HOVER_ALT_M = 2.0
DEFAULT_SETPOINT_GAP_S = 0.1
"""PX4-like autopilots (and the bundled SITL's ``SIM_ACT_LOSS_T``) stop applying motor setpoints older
than about this: after a longer gap the thrust the companion commanded was not what flew."""
DEFAULT_GAP_RECOVERY_S = 0.5
DEFAULT_CLOCK_RESET_SAMPLES = 5
OUTPUTS = ("actuators-mavlink", "rates-mavlink", "actuators-dds")
"""``--output``: per-motor SET_ACTUATOR_CONTROL_TARGET (#139), body rates + thrust SET_ATTITUDE_TARGET,
per-motor actuator_motors over uXRCE-DDS."""


@dataclass(frozen=True, kw_only=True)
class RuntimeConfig:
    """Settings of the companion process (TOML table ``[runtime]`` of ``--config``, or CLI flags)."""

    system_id: int = param(1, lo=1, hi=255, doc="our MAVLink system id (the vehicle's)")
    component_id: int = param(191, lo=1, hi=255, doc="our component id (MAV_COMP_ID_ONBOARD_COMPUTER)")
    target_system: int = param(0, lo=0, hi=255, doc="autopilot system id; 0 = the first one heard")
    output: str = param("actuators-mavlink", choices=OUTPUTS,
                        doc="what the companion commands: motors (MAVLink #139 / DDS) or body rates + thrust")
    inner_hz: float = param(DEFAULT_INNER_HZ, unit="Hz", lo=10.0, hi=2000.0,
                            doc="ATTITUDE_QUATERNION rate requested (inner loop)")
    outer_hz: float = param(DEFAULT_OUTER_HZ, unit="Hz", lo=1.0, hi=1000.0,
                            doc="LOCAL_POSITION_NED rate requested (outer loop)")
    estimates_hz: float = param(DEFAULT_ESTIMATES_HZ, unit="Hz", lo=0.0, hi=100.0,
                                doc="NAMED_VALUE_FLOAT estimates rate (message time; 0 = off)")
    actuator_group: int = param(0, lo=0, hi=3, doc="SET_ACTUATOR_CONTROL_TARGET group_mlx")
    actuator_range: str = param("unit", choices=("unit", "symmetric"),
                                doc="unit: controls 0..1; symmetric: -1..1 (2c - 1)")
    connect_timeout_s: float = param(DEFAULT_CONNECT_TIMEOUT_S, unit="s", lo=0.1, hi=3600.0,
                                     doc="wait this long for the autopilot heartbeat")
    heartbeat_timeout_s: float = param(DEFAULT_HEARTBEAT_TIMEOUT_S, unit="s", lo=0.5, hi=3600.0,
                                       doc="no autopilot heartbeat for this long (wall clock) = link lost: exit 1")
    command_timeout_s: float = param(DEFAULT_COMMAND_TIMEOUT_S, unit="s", lo=0.05, hi=60.0,
                                     doc="wait for each COMMAND_ACK")
    command_retries: int = param(DEFAULT_COMMAND_RETRIES, lo=1, hi=100, doc="tries per command")
    stream_before_offboard_s: float = param(DEFAULT_STREAM_BEFORE_OFFBOARD_S, unit="s", lo=0.0, hi=60.0,
                                            doc="stream setpoints this long (message time) before OFFBOARD")
    attitude_timeout_s: float = param(DEFAULT_ATTITUDE_TIMEOUT_S, unit="s", lo=0.01, hi=3600.0,
                                      doc="no attitude sample for this long (wall clock) = stale")
    position_timeout_s: float = param(DEFAULT_POSITION_TIMEOUT_S, unit="s", lo=0.01, hi=3600.0,
                                      doc="position older than this (message time, or wall clock) = stale")
    setpoint_gap_s: float = param(DEFAULT_SETPOINT_GAP_S, unit="s", lo=0.005, hi=60.0,
                                  doc="a gap between two answered attitude samples longer than this (wall "
                                      "clock, or message time) means the autopilot flew without our "
                                      "setpoints: adaptation frozen for gap_recovery_s")
    gap_recovery_s: float = param(DEFAULT_GAP_RECOVERY_S, unit="s", lo=0.0, hi=60.0,
                                  doc="adaptation stays frozen this long (message time) after a setpoint gap")
    clock_reset_samples: int = param(DEFAULT_CLOCK_RESET_SAMPLES, lo=2, hi=1000,
                                     doc="consecutive samples more than 1 s behind that declare an autopilot "
                                         "clock reset (fewer: outliers, dropped and counted)")
    lockstep: bool = param(False, doc="the autopilot is a lockstep simulator: judge staleness on "
                                      "message time only (wall-clock limits become 30x longer)")
    arm: bool = param(False, doc="arm the vehicle after entering OFFBOARD")
    offboard: bool = param(False, doc="switch the autopilot to OFFBOARD after streaming")
    duration_s: float = param(0.0, unit="s", lo=0.0, hi=1e6,
                              doc="stop after this much autopilot time from the first sample (0 = run until stopped)")
    flight_duration_s: float = param(0.0, unit="s", lo=0.0, hi=1e6,
                                     doc="stop after this much reference time from the start of the flight "
                                         "(scenario time; 0 = no limit)")
    on_exit: str = param("land", choices=("land", "hold", "none"), doc="what to ask the autopilot on exit")
    takeoff_s: float = param(DEFAULT_TAKEOFF_S, unit="s", lo=0.5, hi=120.0,
                             doc="minimum-jerk climb from the current position to the reference start")
    hover_alt_m: float = param(DEFAULT_HOVER_ALT_M, unit="m", lo=0.2, hi=500.0,
                               doc="default reference: hover this high above the take-off point")
    max_rate_rad_s: float = param(35.0, unit="rad/s", lo=1.0, hi=1000.0, doc="body rates above this are rejected")
    max_pos_m: float = param(10000.0, unit="m", lo=1.0, hi=1e7, doc="positions beyond this are rejected")
    max_vel_m_s: float = param(100.0, unit="m/s", lo=1.0, hi=1e4, doc="velocities beyond this are rejected")


def runtime_config_from_toml(path: str | Path | None, **overrides) -> RuntimeConfig:
    """``[runtime]`` table of a TOML file (other tables ignored), then keyword overrides."""
    data = {}
    if path is not None:
        data = dict(load_toml(path).get("runtime", {}))
    data.update({k: v for k, v in overrides.items() if v is not None})
    return build(RuntimeConfig, data, file=path)
