"""MAVLink services of the SITL face: command translation, MAVLink FTP answers, version.

:class:`MavlinkCommands` turns ``COMMAND_LONG`` / ``COMMAND_INT`` into the
core's and the commander's entry points and answers every command with a
``COMMAND_ACK``: unknown commands ``MAV_RESULT_UNSUPPORTED``, fields out of
range (an infinite value anywhere, NaN where a value is needed, reserved
fields not 0/NaN, huge numbers) ``MAV_RESULT_DENIED``. :func:`ftp_reply`
answers MAVLink FTP at once (there is no file system), so clients fall back to
the parameter protocol instead of waiting for a timeout.
"""

from __future__ import annotations

import math
import struct

from pmrac_mav.link.transport import mavlink

from .commander import as_int, finite
from .streams import ID_TO_STREAM

M = mavlink

FLIGHT_SW_VERSION = (1 << 24) | (13 << 16) | (3 << 8) | 255   # reported as PX4 v1.13.3 release
CAPABILITIES = (M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                | M.MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2)


def _package_version() -> str:
    try:
        from pmrac_mav import __version__
        return str(__version__)
    except ImportError:  # pragma: no cover - the package is always importable here
        from importlib.metadata import version
        return version("pmrac-mav")


def _encode_version(text: str) -> int:
    """``major.minor.patch`` as PX4 encodes a version: major << 24 | minor << 16 | patch << 8 | 255
    (255: a release; 0 for anything that is not plain numbers)."""
    parts = text.split("+")[0].split(".")[:3]
    try:
        major, minor, patch = (int(x) for x in (parts + ["0", "0"])[:3])
    except ValueError:
        return 0
    return (major & 0xFF) << 24 | (minor & 0xFF) << 16 | (patch & 0xFF) << 8 | 255


PACKAGE_VERSION = _package_version()
PACKAGE_SW_VERSION = _encode_version(PACKAGE_VERSION)
PACKAGE_VERSION_TEXT = PACKAGE_VERSION.encode("ascii", "replace")[:8].ljust(8, b"\0")


def autopilot_version(system_id: int):
    """PX4's version as this SITL impersonates it (flight_sw_version), this package's version as
    the middleware (``middleware_sw_version`` encoded like PX4's, the version text in
    ``middleware_custom_version``)."""
    return M.MAVLink_autopilot_version_message(
        CAPABILITIES, FLIGHT_SW_VERSION, PACKAGE_SW_VERSION, 0, 0, [0] * 8, list(PACKAGE_VERSION_TEXT),
        [0] * 8, 0, 0, 0x504D524143 + system_id)


FTP_HEADER = struct.Struct("<HBBBBBBI")
"""MAVLink FTP payload header: seq, session, opcode, size, req_opcode, burst_complete, padding, offset."""
FTP_ACK, FTP_NAK = 128, 129
FTP_TERMINATE_SESSION, FTP_RESET_SESSIONS = 1, 2
FTP_PATH_OPCODES = frozenset({3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15})
"""Opcodes that name a file or a session of one (list, open, read, create, write, remove, ...)."""
FTP_ERR_UNKNOWN_COMMAND, FTP_ERR_FILE_NOT_FOUND = 7, 10


def ftp_reply(msg):
    """The answer to a MAVLink FTP request (None for a reply or a short payload): ACK for
    session resets, NAK FileNotFound for anything naming a file, NAK UnknownCommand otherwise."""
    if len(msg.payload) < FTP_HEADER.size:
        return None
    seq, session, opcode, _size, _req, _burst, _pad, _offset = FTP_HEADER.unpack_from(bytes(msg.payload))
    if opcode in (FTP_ACK, FTP_NAK):
        return None  # a reply, not a request
    if opcode in (FTP_TERMINATE_SESSION, FTP_RESET_SESSIONS):
        reply, data = FTP_ACK, b""
    else:
        reply = FTP_NAK
        data = bytes([FTP_ERR_FILE_NOT_FOUND if opcode in FTP_PATH_OPCODES else FTP_ERR_UNKNOWN_COMMAND])
    payload = FTP_HEADER.pack((seq + 1) & 0xFFFF, session, reply, len(data), opcode, 0, 0, 0) + data
    return M.MAVLink_file_transfer_protocol_message(0, msg.get_srcSystem(), msg.get_srcComponent(),
                                                    list(payload.ljust(251, b"\0")))


MAX_INTERVAL_US = 3600e6
"""SET_MESSAGE_INTERVAL: longest period accepted (an hour); longer is denied."""

_COMMANDS = {  # MAV_CMD -> handler method of MavlinkCommands
    M.MAV_CMD_REQUEST_MESSAGE: "_cmd_request_message",
    M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: "_cmd_capabilities",
    M.MAV_CMD_SET_MESSAGE_INTERVAL: "_cmd_set_message_interval",
    M.MAV_CMD_GET_MESSAGE_INTERVAL: "_cmd_get_message_interval",
    M.MAV_CMD_COMPONENT_ARM_DISARM: "_cmd_arm_disarm",
    M.MAV_CMD_DO_SET_MODE: "_cmd_do_set_mode",
    M.MAV_CMD_NAV_LAND: "_cmd_land",
    M.MAV_CMD_NAV_TAKEOFF: "_cmd_takeoff",
    M.MAV_CMD_DO_FLIGHTTERMINATION: "_cmd_terminate",
    M.MAV_CMD_INJECT_FAILURE: "_cmd_inject_failure",
    M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN: "_cmd_reboot",
}



class MavlinkCommands:
    """COMMAND_LONG / COMMAND_INT of one :class:`sitl.mavlink_vehicle.MavlinkVehicle` (module docstring)."""

    def __init__(self, vehicle):
        self.v = vehicle

    def handle(self, msg, link, cmd: int, p, wall: float) -> None:
        if not self.v._for_me(msg):
            return
        self.v.stats[f"cmd_{cmd}"] += 1
        name = _COMMANDS.get(cmd)
        if name is None:
            result, after = M.MAV_RESULT_UNSUPPORTED, []
        elif any(math.isinf(x) for x in p):
            result, after = M.MAV_RESULT_DENIED, []  # no command gives an infinite parameter a meaning
        else:
            result, after = getattr(self, name)(p)
        if result != M.MAV_RESULT_ACCEPTED:
            self.v.stats["cmd_not_accepted"] += 1
        link.send(M.MAVLink_command_ack_message(cmd, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))
        for out in after:
            if callable(out):
                out(wall)   # an action that follows the ACK (reboot)
            else:
                link.send(out)

    # each returns (MAV_RESULT, messages to send after the ACK); fields are finite or NaN here
    def _cmd_request_message(self, p):
        msg_id = as_int(p[0], 0, 0xFFFFFF)
        if msg_id is None:
            return M.MAV_RESULT_DENIED, []
        if msg_id == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return M.MAV_RESULT_ACCEPTED, [autopilot_version(self.v.opt.system_id)]
        name = ID_TO_STREAM.get(msg_id)
        if name is None:
            return M.MAV_RESULT_UNSUPPORTED, []
        return M.MAV_RESULT_ACCEPTED, [self.v.streams.builder.message(name, self.v.core)]

    def _cmd_capabilities(self, p):
        return M.MAV_RESULT_ACCEPTED, [autopilot_version(self.v.opt.system_id)]

    def _cmd_set_message_interval(self, p):
        msg_id = as_int(p[0], 0, 0xFFFFFF)
        if msg_id is None or not finite(p[1]) or p[1] > MAX_INTERVAL_US:
            return M.MAV_RESULT_DENIED, []
        name = ID_TO_STREAM.get(msg_id)
        if name is None:
            return M.MAV_RESULT_UNSUPPORTED, []
        if p[1] < 0 and self.v.clock.lockstep and name == "ATTITUDE_QUATERNION":
            return M.MAV_RESULT_DENIED, []  # lockstep needs its sample stream
        self.v.streams.set_interval(name, p[1], self.v.plant.step_count)
        return M.MAV_RESULT_ACCEPTED, []

    def _cmd_get_message_interval(self, p):
        msg_id = as_int(p[0], 0, 0xFFFFFF)
        if msg_id is None:
            return M.MAV_RESULT_DENIED, []
        name = ID_TO_STREAM.get(msg_id)
        if name is None:
            return M.MAV_RESULT_UNSUPPORTED, []
        return M.MAV_RESULT_ACCEPTED, [M.MAVLink_message_interval_message(msg_id, self.v.streams.interval_us(name))]

    def _cmd_arm_disarm(self, p):
        if not _reserved(p, 2, 3, 4, 5, 6):
            return M.MAV_RESULT_DENIED, []
        return self.v.commander.arm_disarm(p[0], p[1]), []

    def _cmd_do_set_mode(self, p):
        if not _reserved(p, 3, 4, 5, 6):
            return M.MAV_RESULT_DENIED, []
        return self.v.commander.set_mode_command(p[0], p[1], p[2]), []

    def _cmd_land(self, p):
        if not (_reserved(p, 0, 1, 2) and _position_ok(p)):
            return M.MAV_RESULT_DENIED, []
        return self.v.commander.land(), []

    def _cmd_takeoff(self, p):
        if not (_reserved(p, 1, 2) and _optional_in(p[0], -90.0, 90.0) and _position_ok(p)):
            return M.MAV_RESULT_DENIED, []
        return self.v.commander.takeoff(), []

    def _cmd_terminate(self, p):
        value = as_int(p[0], 0, 1)
        if value is None or not _reserved(p, 1, 2, 3, 4, 5, 6):
            return M.MAV_RESULT_DENIED, []
        return self.v.commander.terminate(value), []

    def _cmd_reboot(self, p):
        action = as_int(p[0], 0, 3)
        if action is None or not _reserved(p, 1, 2, 3, 4, 5, 6):
            return M.MAV_RESULT_DENIED, []
        if action == 0:
            return M.MAV_RESULT_ACCEPTED, []
        if action != 1:
            return M.MAV_RESULT_UNSUPPORTED, []   # shutdown, bootloader: nothing to do in a simulator
        if self.v.commander.armed:
            self.v.core.status(M.MAV_SEVERITY_WARNING, "reboot denied: armed")
            return M.MAV_RESULT_DENIED, []
        if self.v.clock.lockstep:
            self.v.core.status(M.MAV_SEVERITY_WARNING, "reboot denied: not in lockstep (restart the SITL)")
            return M.MAV_RESULT_DENIED, []
        return M.MAV_RESULT_ACCEPTED, [self.v._reboot]

    def _cmd_inject_failure(self, p):
        return self.v.core.inject_failure_command(p[0], p[1], p[2]), []


def _reserved(p, *indices) -> bool:
    """Reserved command parameters are 0 or NaN (anything else: a malformed command)."""
    return all(p[i] == 0.0 or p[i] != p[i] for i in indices)


def _optional_in(v, lo: float, hi: float) -> bool:
    """NaN ("use the default") or a value in [lo, hi]."""
    return v != v or lo <= v <= hi


def _position_ok(p) -> bool:
    """Yaw (param 4, deg), latitude, longitude (5, 6, deg) and altitude (7, m) of a NAV command:
    NaN (current) or in range."""
    return (_optional_in(p[3], -360.0, 360.0) and _optional_in(p[4], -90.0, 90.0)
            and _optional_in(p[5], -180.0, 180.0) and _optional_in(p[6], -1000.0, 100000.0))
