"""MAVLink 2 framing of the simulator API messages, with pymavlink's own encoder.

PX4's ``simulator_mavlink`` ignores the sender ids; the simulator's frames
carry system 1, component 51 and a sequence number that advances per frame.

:class:`HilCodec` packs ``HIL_SENSOR`` / ``HIL_GPS`` / ``HIL_STATE_QUATERNION`` / ``ODOMETRY``
and splits PX4's TCP byte stream into messages. A TCP stream has no datagram
boundaries, so frames are parsed incrementally (pymavlink's parser in robust
mode): garbage and frames with a bad CRC are counted in ``bad_frames`` and
skipped, never raised.
"""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink2

M = mavlink2
SIM_SYSTEM_ID = 1
SIM_COMPONENT_ID = 51
ARMED_FLAG = 128           # HIL_ACTUATOR_CONTROLS.mode & 128: MAV_MODE_FLAG_SAFETY_ARMED
LOCKSTEP_FLAG = 1          # HIL_ACTUATOR_CONTROLS.flags & 1: PX4 built with the lockstep scheduler


class HilCodec:
    """Pack the simulator's messages and parse PX4's stream (one codec per connection)."""

    def __init__(self, system_id: int = SIM_SYSTEM_ID, component_id: int = SIM_COMPONENT_ID):
        self.mav = M.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self.mav.robust_parsing = True
        self.bad_frames = 0
        self.rx_bytes = 0

    # ------------------------------------------------------------------ out
    def pack(self, msg) -> bytes:
        raw = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        return raw

    def hil_sensor(self, time_usec: int, values, fields_updated: int, sensor_id: int = 0) -> bytes:
        """``values``: xacc..zacc, xgyro..zgyro, xmag..zmag, abs_pressure, diff_pressure,
        pressure_alt, temperature (the field order of :class:`~.sensors.HilSensors`)."""
        return self.pack(M.MAVLink_hil_sensor_message(int(time_usec), *values, int(fields_updated),
                                                      int(sensor_id)))

    def hil_gps(self, fields: dict) -> bytes:
        return self.pack(M.MAVLink_hil_gps_message(**fields))

    def hil_state_quaternion(self, fields: dict) -> bytes:
        return self.pack(M.MAVLink_hil_state_quaternion_message(**fields))

    def odometry(self, fields: dict) -> bytes:
        return self.pack(M.MAVLink_odometry_message(**fields))

    def hil_actuator_controls(self, time_usec: int, controls, mode: int, flags: int) -> bytes:
        """(For fake autopilots in tests, and for symmetry.)"""
        c = [float(v) for v in controls] + [0.0] * (16 - len(controls))
        return self.pack(M.MAVLink_hil_actuator_controls_message(int(time_usec), c[:16], int(mode), int(flags)))

    # ------------------------------------------------------------------ in
    def feed(self, data: bytes) -> list:
        """Messages completed by ``data`` (any chunk of the stream); bad frames are counted and dropped."""
        self.rx_bytes += len(data)
        out = []
        msgs = self.mav.parse_buffer(data)
        if not msgs:
            return out
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                self.bad_frames += 1
            else:
                out.append(m)
        return out
