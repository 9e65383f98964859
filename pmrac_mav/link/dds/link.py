"""The companion's autopilot link over uXRCE-DDS (``--output actuators-dds``).

:class:`DdsAutopilot` implements :class:`~pmrac_mav.link.autopilot.AutopilotLink`
with one cyclonedds participant that talks to PX4's ``uxrce_dds_client``
through the Micro XRCE-DDS agent (or to the bundled SITL's DDS face, which is
a DDS participant itself). Topics (PX4 names; ``_v<N>`` for versioned
messages, taken from :mod:`.px4_msgs`):

==========================================  ===========================================
``rt/fmu/out/vehicle_odometry``             PositionSample (NED) and, with
                                            ``inner="odometry"`` (or ``auto`` on a
                                            stock PX4), AttitudeSample (q, ω)
``rt/fmu/out/vehicle_angular_velocity``     ``inner="attitude"`` (or ``auto`` when PX4
``rt/fmu/out/vehicle_attitude``             publishes it): AttitudeSample per rate
                                            sample: PX4's filtered body rates + its
                                            attitude (propagated to the rate sample's
                                            time if older)
``rt/fmu/out/sensor_combined``              ``inner="imu"``: AttitudeSample per IMU
                                            sample PX4 sends: gyro + attitude propagated
                                            from the latest odometry quaternion
``rt/fmu/out/vehicle_status_v2``            VehicleStatus (armed, nav_state → mode)
``rt/fmu/out/vehicle_land_detected``        LandedState
``rt/fmu/out/vehicle_command_ack_v1``       CommandAck (to our system/component only)
``rt/fmu/in/offboard_control_mode``         direct_actuator = true, 20 Hz
``rt/fmu/in/actuator_motors``               MotorCommand: control[0..3], NaN = stopped
``rt/fmu/in/vehicle_command``               OFFBOARD / HOLD / LAND / ARM / DISARM
``rt/fmu/in/vehicle_thrust_setpoint``       collective thrust (mean of the motor
                                            commands) for PX4's land detector, 20 Hz
==========================================  ===========================================

Motor order: this project's rotors are mapped onto PX4's ``CA_ROTORn`` by
geometry (:func:`motor_map`); for the PX4 quad-X both are front-right,
rear-left, front-left, rear-right, so the map is the identity -- checked, not
assumed.

Time: PX4 stamps what it publishes with its clock shifted into the agent's
clock when ``UXRCE_DDS_SYNCT=1`` (the default; then ``timestamp`` is UNIX µs of
the agent's host) or with its boot clock otherwise. Samples carry
``timestamp_sample`` minus a fixed base (the first sample's time, whole
seconds, minus 10 s) so the companion sees small times of one clock; a
:class:`MotorCommand`'s ``t_us`` is shifted back and sent as
``actuator_motors.timestamp_sample`` (what a lockstep simulator waits for).
``timestamp`` of everything sent is 0: PX4 stamps it on receipt (its
deserialiser replaces 0 by ``hrt_absolute_time()``), which is right whatever
the time sync state.

Stream rates cannot be changed over DDS: they are PX4's ``dds_topics.yaml``
rate limits (``vehicle_odometry`` 100 Hz; topics without a limit, such as
``sensor_combined``, are polled every 10 ms = 100 Hz by the client;
``vehicle_angular_velocity`` is not sent by a stock build). With ``rate_limit``
1000 on ``vehicle_attitude`` and ``vehicle_angular_velocity`` PX4 sends both at
its IMU rate (250 Hz in SITL, measured), and ``auto`` runs the inner loop on them. A
STREAM_RATE command is therefore acknowledged locally (counted as
``stream_rate_fixed``) and sets the link's own rate limit instead: position
samples (default 50 Hz) and attitude samples are the first sample of each
period of the sample clock (a bucket rule on the stamp), which is also how
the bundled SITL's DDS face knows which sample is the outer loop's.
:attr:`DdsAutopilot.notes` says what rates to expect. Estimates for a ground
station have no PX4 DDS topic and are dropped (counted).

Liveness and errors: PX4 publishes ``vehicle_status`` about twice a second;
the companion's staleness checks work on the samples as with MAVLink. If
nothing arrives, :meth:`DdsAutopilot.diagnose` explains why in one line
(no DDS participant at all = agent not running or PX4 not connected to it;
PX4 topics present but with other message versions = a PX4 whose messages
this build does not speak).
"""

from __future__ import annotations

import asyncio
import math
import sys
import threading
import time

from ..autopilot import (
    AckResult, AttitudeSample, AutopilotLink, Command, CommandAck, CommandKind, EstimateValues, LandedState,
    LinkClosed, MotorCommand, PositionSample, RatesThrustCommand, VehicleStatus,
)
from .participant import DdsError, Participant, split_version, topic_name

# PX4 quad-X rotor positions, CA_ROTOR0..3 (signs of x forward, y right): FR, RL, FL, RR
PX4_QUADX_SIGNS = ((1, 1), (-1, -1), (1, -1), (-1, 1))

# PX4 nav_state → the mode names MAVLink links report (pmrac_mav.link.transport.px4_mode_name)
NAV_STATE_NAMES = {
    0: "MANUAL", 1: "ALTCTL", 2: "POSCTL", 3: "AUTO_MISSION", 4: "AUTO_LOITER", 5: "AUTO_RTL",
    6: "POSCTL", 8: "ALTCTL", 10: "ACRO", 12: "AUTO_DESCEND", 13: "AUTO_TERMINATION", 14: "OFFBOARD",
    15: "STABILIZED", 17: "AUTO_TAKEOFF", 18: "AUTO_LAND", 19: "AUTO_FOLLOW_TARGET", 20: "AUTO_PRECLAND",
    21: "AUTO_ORBIT", 22: "AUTO_VTOL_TAKEOFF",
}
NAV_STATE_OFFBOARD = 14
ARMING_STATE_ARMED = 2

_RESULT = {0: AckResult.ACCEPTED, 1: AckResult.TEMPORARILY_REJECTED, 2: AckResult.DENIED,
           3: AckResult.UNSUPPORTED, 4: AckResult.FAILED, 5: AckResult.IN_PROGRESS, 6: AckResult.CANCELLED}
CMD_DO_SET_MODE = 176
CMD_ARM_DISARM = 400
CMD_INJECT_FAILURE = 420
_CMD_FAMILY = {CMD_DO_SET_MODE: "mode", CMD_ARM_DISARM: "arm"}

OUT = {  # what the link reads: (topic base, message)
    "odometry": ("fmu/out/vehicle_odometry", "VehicleOdometry"),
    "imu": ("fmu/out/sensor_combined", "SensorCombined"),
    "attitude": ("fmu/out/vehicle_attitude", "VehicleAttitude"),
    "rates": ("fmu/out/vehicle_angular_velocity", "VehicleAngularVelocity"),
    "status": ("fmu/out/vehicle_status", "VehicleStatus"),
    "landed": ("fmu/out/vehicle_land_detected", "VehicleLandDetected"),
    "ack": ("fmu/out/vehicle_command_ack", "VehicleCommandAck"),
}
IN = {  # what the link writes
    "offboard": ("fmu/in/offboard_control_mode", "OffboardControlMode"),
    "motors": ("fmu/in/actuator_motors", "ActuatorMotors"),
    "command": ("fmu/in/vehicle_command", "VehicleCommand"),
    "thrust": ("fmu/in/vehicle_thrust_setpoint", "VehicleThrustSetpoint"),
}
INNER_SOURCES = ("auto", "odometry", "attitude", "imu")
ATTITUDE_MAX_AGE_US = 20_000  # a vehicle_attitude older than this is not paired with a rate sample
AUTO_HOLD_US = 50_000         # auto: odometry attitude is used again this long after the last rate pair
DEFAULT_POSITION_HZ = 50.0  # position samples (outer loop) until a STREAM_RATE command says otherwise
OFFBOARD_PERIOD_S = 0.05   # offboard_control_mode at 20 Hz (PX4 needs > 2 Hz)
SWITCH_INTERVAL_S = 0.0005


def motor_map(rotor_xy) -> tuple[int, ...]:
    """PX4 ``CA_ROTOR`` index of each of this project's rotors, from their (x, y) positions.

    Raises :class:`DdsError` unless the rotors form a quad-X whose corners each
    match one of PX4's quad-X corners.
    """
    pts = [(float(x), float(y)) for x, y in rotor_xy]
    if len(pts) != 4:
        raise DdsError(f"actuators-dds knows PX4's quad-X only; this vehicle has {len(pts)} rotors")
    out = []
    for x, y in pts:
        s = (1 if x > 0 else -1 if x < 0 else 0, 1 if y > 0 else -1 if y < 0 else 0)
        if s not in PX4_QUADX_SIGNS:
            raise DdsError(f"rotor at x={x:g} m, y={y:g} m is not a PX4 quad-X corner")
        out.append(PX4_QUADX_SIGNS.index(s))
    if sorted(out) != [0, 1, 2, 3]:
        raise DdsError("two rotors sit on the same quad-X corner")
    return tuple(out)


def _quat_mul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw)


def propagate(q, omega, dt: float):
    """``q`` (w, x, y, z; body→NED) advanced by body rates ``omega`` held for ``dt`` (exact for constant ω)."""
    wx, wy, wz = omega
    n = math.sqrt(wx * wx + wy * wy + wz * wz)
    half = 0.5 * n * dt
    if n < 1e-12:
        return q
    s = math.sin(half) / n
    r = _quat_mul(q, (math.cos(half), wx * s, wy * s, wz * s))
    m = math.sqrt(sum(c * c for c in r))
    return tuple(c / m for c in r)


class DdsAutopilot(AutopilotLink):
    """:class:`AutopilotLink` over DDS (see module docstring).

    ``domain_id``: PX4's ``UXRCE_DDS_DOM_ID`` / ``ROS_DOMAIN_ID``; ``namespace``: the
    client's ``-n`` (``UXRCE_DDS_NS_IDX``); ``interface``: network interface address
    or name for cyclonedds (``127.0.0.1`` = loopback only; ``None`` = leave
    cyclonedds' own configuration, e.g. ``CYCLONEDDS_URI``, alone); ``inner``:
    what triggers the inner loop (``auto``: PX4's vehicle_attitude + vehicle_angular_velocity
    while they arrive, else vehicle_odometry; ``odometry``; ``attitude``; ``imu``); ``rotor_xy``: the
    vehicle's rotor positions for :func:`motor_map` (None = PX4 order).
    """

    name = "dds"
    outputs = frozenset({"motors"})

    def __init__(self, *, domain_id: int = 0, namespace: str = "", interface: str | None = "127.0.0.1",
                 peers: tuple[str, ...] | None = None, inner: str = "auto", rotor_xy=None,
                 system_id: int = 1, component_id: int = 191, target_system: int = 0):
        super().__init__()
        if inner not in INNER_SOURCES:
            raise DdsError(f"inner loop source must be one of {', '.join(INNER_SOURCES)}, got {inner!r}")
        self.domain_id = int(domain_id)
        self.namespace = namespace
        self.interface = interface
        self.peers = peers
        self.inner = inner
        self.map = motor_map(rotor_xy) if rotor_xy is not None else (0, 1, 2, 3)
        self.system_id = int(system_id)
        self.component_id = int(component_id)
        self.target_system = int(target_system) or None
        self.dp: Participant | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._closed = True
        self._base_us: int | None = None
        self._last_t_us = None
        self._q_ref = None          # (t_us, q) from the latest odometry, for imu propagation
        self._q_prop = None         # (t_us, q) propagated to the latest imu sample
        self._att = None            # (stamp_us, q) of the latest vehicle_attitude
        self._last_pair_us = None   # stamp of the latest attitude + rate pair emitted
        self._last_offboard = -1e9
        self._last_offboard_t_us = None
        self._period_us = {"position": int(round(1e6 / DEFAULT_POSITION_HZ)), "attitude": 0}
        self._bucket = {"position": None, "attitude": None}
        self._src_last = {}
        self._src_iv = {}
        self._readers = {}
        self._w = {}
        self._msgs = None
        self._seen = set()
        self._diagnosis: str | None = None
        self._lock = threading.Lock()
        self.t_open_s = None
        self.notes = (f"DDS domain {self.domain_id}: inner loop on " + _INNER_NOTES[inner]
                      + "; stream rates are set in PX4's dds_topics.yaml, not by commands")

    # -- lifecycle -----------------------------------------------------------
    async def open(self) -> None:
        self._loop = asyncio.get_running_loop()
        # cyclonedds delivers samples on its own threads: a short GIL switch interval lets the event
        # loop take over a handed-over sample promptly (Python's default is 5 ms)
        if sys.getswitchinterval() > SWITCH_INTERVAL_S:
            sys.setswitchinterval(SWITCH_INTERVAL_S)
        self.dp = Participant(self.domain_id, interface=self.interface, peers=self.peers, namespace=self.namespace)
        self._msgs = self.dp.msgs
        for key, (base, msg) in IN.items():
            self._w[key] = self.dp.writer(base, msg)
        wanted = ["odometry", "status", "landed", "ack"] + _INNER_TOPICS[self.inner]
        for key in wanted:
            base, msg = OUT[key]
            self._readers[key] = self.dp.reader(base, msg, self._listener(key))
        self._closed = False
        self.t_open_s = time.monotonic()

    def _listener(self, key: str):
        loop = self._loop
        handle = getattr(self, "_on_" + key)

        def cb(sample):  # cyclonedds' listener thread: stamp, hand over to the event loop
            t_rx = time.perf_counter()
            if not self._closed:
                try:
                    loop.call_soon_threadsafe(handle, sample, t_rx)
                except RuntimeError:  # loop closed under us
                    pass
        return cb

    async def close(self) -> None:
        if self._closed and self.dp is None:
            return
        if self.dp is not None and self._diagnosis is None:
            try:
                self._diagnosis = self._diagnose_now()  # kept for diagnose() after the close
            except Exception:  # noqa: BLE001 - diagnosis is advisory
                self._diagnosis = None
        self._closed = True
        dp, self.dp = self.dp, None
        if dp is not None:
            dp.close()
        self._emit(None)

    @property
    def closed(self) -> bool:
        return self._closed

    # -- time ----------------------------------------------------------------
    def _t(self, stamp_us: int) -> int:
        if self._base_us is None:
            self._base_us = max(0, (int(stamp_us) // 1_000_000 - 10) * 1_000_000)
        return int(stamp_us) - self._base_us

    # -- receive (event loop) --------------------------------------------------
    def _on_odometry(self, s, t_rx: float) -> None:
        self._seen.add("odometry")
        if s.pose_frame != 1 or s.velocity_frame != 1:  # NED only
            self.counters["odometry_frame_not_ned"] += 1
            return
        stamp = int(s.timestamp_sample or s.timestamp)
        t_us = self._t(stamp)
        q = tuple(float(c) for c in s.q)
        pos_due = self._due("position", stamp)
        att_from_odometry = self.inner == "odometry" or (
            self.inner == "auto" and (self._last_pair_us is None or not 0 <= stamp - self._last_pair_us <= AUTO_HOLD_US))
        att_due = att_from_odometry and self._due("attitude", stamp, "odometry_att")
        if pos_due:
            self._emit(PositionSample(t_us, tuple(float(c) for c in s.position),
                                      tuple(float(c) for c in s.velocity), t_rx))
        if att_from_odometry:
            if att_due:
                self.counters["inner_from_odometry"] += 1
                self._emit(AttitudeSample(t_us, q, tuple(float(c) for c in s.angular_velocity), t_rx))
        elif self.inner == "imu" and all(math.isfinite(c) for c in q):
            self._q_ref = (t_us, q)

    def _due(self, stream: str, stamp_us: int, source: str = "odometry") -> bool:
        """Rate limit on sample time: the first sample of each period (a bucket rule on the absolute
        stamp, so a simulator on the same grid knows which sample is the outer loop's). A source
        that is not clearly faster than the rate asked for (PX4's 100 Hz with 8/12 ms jitter asked
        for 100 Hz) passes unchanged: a bucket rule would drop every other jittered sample."""
        period = self._period_us[stream]
        last = self._src_last.get(source)
        self._src_last[source] = stamp_us
        if last is not None and 0 < stamp_us - last < 1_000_000:
            iv = self._src_iv.get(source)
            d = stamp_us - last
            self._src_iv[source] = d if iv is None else 0.9 * iv + 0.1 * d
        iv = self._src_iv.get(source)
        if period <= 0 or iv is None or period <= 1.3 * iv:
            return True
        b = stamp_us // period
        if b == self._bucket[stream]:
            self.counters[f"{stream}_decimated"] += 1
            return False
        self._bucket[stream] = b
        return True

    def _on_attitude(self, s, t_rx: float) -> None:
        self._seen.add("attitude")
        q = tuple(float(c) for c in s.q)
        if all(math.isfinite(c) for c in q):
            self._att = (int(s.timestamp_sample or s.timestamp), q)
        else:
            self.counters["attitude_nonfinite"] += 1

    def _on_rates(self, s, t_rx: float) -> None:
        """One inner-loop sample per vehicle_angular_velocity: PX4's filtered rates and its attitude of
        the same IMU sample (propagated over the gap when the attitude is older, at most 20 ms)."""
        self._seen.add("rates")
        stamp = int(s.timestamp_sample or s.timestamp)
        if self._att is None:
            self.counters["rates_before_attitude"] += 1
            return
        t_att, q = self._att
        age = stamp - t_att
        if not 0 <= age <= ATTITUDE_MAX_AGE_US:
            self.counters["rates_attitude_unpaired"] += 1  # attitude stream late, stale or ahead
            return
        if not self._due("attitude", stamp, "rates"):
            return
        w = tuple(float(c) for c in s.xyz)
        if age and all(math.isfinite(c) for c in w):
            q = propagate(q, w, age * 1e-6)
        self._last_pair_us = stamp
        self.counters["inner_from_attitude"] += 1
        self._emit(AttitudeSample(self._t(stamp), q, w, t_rx))  # non-finite: the companion rejects and counts it

    def _on_imu(self, s, t_rx: float) -> None:
        self._seen.add("imu")
        stamp = int(s.timestamp)
        t_us = self._t(stamp)
        if not self._due("attitude", stamp, "imu"):
            return
        w = tuple(float(c) for c in s.gyro_rad)
        if self._q_ref is None:
            self.counters["imu_before_attitude"] += 1
            return
        if not all(math.isfinite(c) for c in w):
            self._emit(AttitudeSample(t_us, self._q_ref[1], w, t_rx))  # the companion rejects and counts it
            return
        # propagate from the newer of (latest odometry q, last propagated q) to this sample
        t0, q0 = self._q_ref
        if self._q_prop is not None and self._q_prop[0] > t0:
            t0, q0 = self._q_prop
        dt = (t_us - t0) * 1e-6
        q = propagate(q0, w, dt) if 0.0 < dt < 0.2 else q0
        self._q_prop = (t_us, q)
        self._emit(AttitudeSample(t_us, q, w, t_rx))

    def _on_status(self, s, t_rx: float) -> None:
        self._seen.add("status")
        sys_id = int(s.system_id) or 1
        if self.target_system is None:
            self.target_system = sys_id
        if sys_id != self.target_system:
            self.counters["ignored_foreign"] += 1
            return
        nav = int(s.nav_state)
        self._emit(VehicleStatus(sys_id, int(s.arming_state) == ARMING_STATE_ARMED,
                                 NAV_STATE_NAMES.get(nav, f"NAV_STATE{nav}"), nav == NAV_STATE_OFFBOARD, t_rx))

    def _on_landed(self, s, t_rx: float) -> None:
        self._seen.add("landed")
        self._emit(LandedState(bool(s.landed), t_rx))

    def _on_ack(self, s, t_rx: float) -> None:
        if int(s.target_system) not in (0, self.system_id) or int(s.target_component) not in (0, self.component_id):
            self.counters["ack_not_for_us"] += 1
            return
        family = _CMD_FAMILY.get(int(s.command))
        if family is None:
            return
        self._emit(CommandAck(family, _RESULT.get(int(s.result), AckResult.FAILED), t_rx))

    # -- send ----------------------------------------------------------------
    def send(self, item) -> None:
        if self._closed:
            raise LinkClosed("DDS link closed")
        m = self._msgs
        if type(item) is MotorCommand:
            c = item.controls
            control = [math.nan] * 12
            for i, px4_i in enumerate(self.map):
                x = float(c[i])
                control[px4_i] = min(max(x, 0.0), 1.0) if math.isfinite(x) else math.nan
            now = time.monotonic()
            t_abs = int(item.t_us) + (self._base_us or 0)
            if (now - self._last_offboard >= OFFBOARD_PERIOD_S or self._last_offboard_t_us is None
                    or t_abs - self._last_offboard_t_us >= OFFBOARD_PERIOD_S * 1e6):
                self._send_offboard_mode(t_abs)
                self._last_offboard = now
                # PX4's multicopter land detector judges "low throttle" from vehicle_thrust_setpoint,
                # which nothing publishes when the allocator is bypassed: without this, PX4 detects a
                # landing in flight and disarms (measured on PX4 main + SIH)
                fin = [x for x in control[:4] if x == x]
                thrust = sum(fin) / 4.0 if fin else 0.0
                self._w["thrust"](m.VehicleThrustSetpoint(timestamp=0, timestamp_sample=max(t_abs, 0),
                                                          xyz=[0.0, 0.0, -thrust]))
            self._w["motors"](m.ActuatorMotors(timestamp=0, timestamp_sample=max(t_abs, 0), control=control))
        elif type(item) is Command:
            self._send_command(item)
        elif type(item) is EstimateValues:
            self.counters["estimates_not_carried"] += 1
        elif type(item) is RatesThrustCommand:
            raise TypeError("the DDS link carries motor commands only (use --output rates-mavlink for rates)")
        else:
            raise TypeError(f"cannot send {type(item).__name__} to an autopilot")

    def _send_offboard_mode(self, t_abs_us: int | None = None) -> None:
        self._last_offboard_t_us = t_abs_us
        self._w["offboard"](self._msgs.OffboardControlMode(timestamp=0, direct_actuator=True))

    def _send_command(self, cmd: Command) -> None:
        k = cmd.kind
        if k is CommandKind.STREAM_RATE:
            # PX4's DDS rates are fixed by dds_topics.yaml; the link delivers at most the rate asked for
            if cmd.stream in self._period_us:
                self._period_us[cmd.stream] = int(round(1e6 / cmd.hz)) if cmd.hz > 0 else 0
                self._bucket[cmd.stream] = None
            self.counters["stream_rate_fixed"] += 1
            self._loop.call_soon(self._emit, CommandAck("stream", AckResult.ACCEPTED, time.perf_counter()))
            return
        if k is CommandKind.OFFBOARD:
            cid, p = CMD_DO_SET_MODE, (1.0, 6.0, 0.0)
        elif k is CommandKind.HOLD:
            cid, p = CMD_DO_SET_MODE, (1.0, 4.0, 3.0)
        elif k is CommandKind.LAND:
            cid, p = CMD_DO_SET_MODE, (1.0, 4.0, 6.0)
        elif k is CommandKind.ARM:
            cid, p = CMD_ARM_DISARM, (1.0,)
        elif k is CommandKind.DISARM:
            cid, p = CMD_ARM_DISARM, (0.0,)
        else:  # pragma: no cover - CommandKind is closed
            raise TypeError(f"unknown command {k}")
        self.vehicle_command(cid, *p, confirmation=min(max(cmd.attempt - 1, 0), 255))

    def vehicle_command(self, command: int, *params: float, confirmation: int = 0) -> None:
        """Publish one ``vehicle_command`` (params 1..7; 5 and 6 are float64 in PX4)."""
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        self._w["command"](self._msgs.VehicleCommand(
            timestamp=0, param1=p[0], param2=p[1], param3=p[2], param4=p[3], param5=p[4], param6=p[5],
            param7=p[6], command=int(command), target_system=self.target_system or 1, target_component=1,
            source_system=self.system_id, source_component=self.component_id, confirmation=int(confirmation),
            from_external=True))

    # -- diagnosis -------------------------------------------------------------
    def diagnose(self) -> str | None:
        """Why nothing arrives, in one line (None if telemetry is flowing); after :meth:`close`,
        the diagnosis made at the close."""
        if self.dp is None:
            return self._diagnosis
        return self._diagnose_now()

    def _diagnose_now(self) -> str | None:
        needed = {"status", "odometry"} | ({"rates", "attitude"} if self.inner == "attitude" else set())
        if needed <= self._seen:
            return None
        extra = ("attitude", "rates") if self.inner == "attitude" else ()
        return diagnose_topics(self.dp.remote_topics(), self.dp.msgs, self.namespace, self.domain_id, extra)


_INNER_TOPICS = {"auto": ["attitude", "rates"], "odometry": [], "attitude": ["attitude", "rates"], "imu": ["imu"]}
_INNER_NOTES = {
    "auto": "vehicle_attitude + vehicle_angular_velocity when PX4 sends them (not in PX4's default "
            "dds_topics.yaml), else vehicle_odometry (PX4 default ~100 Hz)",
    "odometry": "vehicle_odometry (PX4 default ~100 Hz)",
    "attitude": "vehicle_attitude + vehicle_angular_velocity (needs rate_limit entries in PX4's dds_topics.yaml)",
    "imu": "sensor_combined (PX4 default 100 Hz) with attitude propagated from vehicle_odometry",
}


def diagnose_topics(remote: set[str], msgs, namespace: str, domain_id: int, extra: tuple = ()) -> str | None:
    """One line on what is wrong with the PX4 topics seen in ``remote`` (None = nothing wrong)."""
    ns = namespace.strip("/")
    prefix = f"rt/{ns}/fmu/" if ns else "rt/fmu/"
    px4 = {t for t in remote if t.startswith(prefix)}
    if not remote:
        return (f"no DDS participant in domain {domain_id}: is the Micro XRCE-DDS agent running "
                "(MicroXRCEAgent udp4 -p 8888) and PX4's uxrce_dds_client connected to it "
                "(UXRCE_DDS_CFG, UXRCE_DDS_DOM_ID / ROS_DOMAIN_ID)?")
    if not px4:
        others = sorted({t.split("/fmu/")[0] for t in remote if "/fmu/" in t})
        hint = f" (PX4 topics found under {', '.join(others)}: set the namespace)" if others else ""
        return f"DDS domain {domain_id} has participants but no PX4 topics under {prefix}{hint}"
    for key in ("odometry", "status", "landed", "ack", *extra):
        base, name = OUT[key]
        want = topic_name(base, msgs.MESSAGES[name], namespace)
        if want in px4:
            continue
        stem, _ = split_version(want)
        found = sorted(t for t in px4 if split_version(t)[0] == stem)
        if found:
            return (f"PX4 publishes {found[0]} but this build speaks {want} "
                    f"({name} MESSAGE_VERSION {msgs.MESSAGES[name].MESSAGE_VERSION}): a PX4 with other message "
                    "versions; regenerate pmrac_mav/link/dds/px4_msgs.py from that PX4 tree")
        return f"PX4 does not publish {want}: enable it in PX4's dds_topics.yaml and rebuild PX4"
    return None
