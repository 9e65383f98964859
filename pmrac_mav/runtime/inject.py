"""Live fault and wind injection over standard MAVLink (INTERFACES §2, §3).

One event (``pmrac-mav inject``) or a whole scenario timeline
(``pmrac-mav profile play``), sent with the two standard mechanisms the SITL
(and a PX4 / ArduPilot SITL) understands:

- ``MAV_CMD_INJECT_FAILURE`` (unit ``FAILURE_UNIT_SYSTEM_MOTOR`` = 101, type
  OFF = 1 / OK = 0, instance = 1-based motor) for motor off / on. As MAVSDK's
  ``FailureAsync.inject`` does, ``SYS_FAILURE_EN`` is read first and nothing is
  sent if it is 0.
- ``PARAM_SET`` for rotor efficiency (``SIM_MOTn_EFF``) and wind
  (``SIM_WIND_SPD``, ``SIM_WIND_DIR`` from-direction, ``SIM_WIND_TURB``,
  ``SIM_WIND_TC``), confirmed by the echoed ``PARAM_VALUE``.

Two interchangeable backends behind :class:`Injector`:
:class:`PymavlinkInjector` (our transport; also reads the vehicle's clock for
profiles) and :class:`MavsdkInjector` (MAVSDK 4.1 ``FailureAsync`` /
``ParamAsync``).

Profiles reuse the scenario timeline semantics of
:mod:`pmrac_mav.model.timeline` (``efficiencies_at``, ``wind_at``): rotor
and wind ramps and (1 - cos) gusts are sent as a series of parameter updates
(at :data:`PROFILE_TICK_S` of vehicle time); vertical wind and payload events
cannot be expressed with these parameters and are reported and skipped.
Profile time runs on the vehicle's clock (``time_boot_ms`` of its telemetry),
so a profile played against a lockstep SITL keeps its timing.
"""

from __future__ import annotations

import asyncio
import math
import sys
import time

import numpy as np

from ..model.timeline import efficiencies_at, wind_at
from ..model.wind import horizontal_wind
from ..link.transport import (
    AUTOPILOT_COMPONENT_ID, PymavlinkTransport, TransportClosed, decode_param_int, encode_param_int, is_armed,
    mavlink as M, param_id_str, parse_url,
)

FAILURE_UNIT_SYSTEM_MOTOR = 101
FAILURE_TYPE_OK = 0
FAILURE_TYPE_OFF = 1
GCS_SYSTEM_ID = 255
GCS_COMPONENT_ID = 190          # MAV_COMP_ID_MISSIONPLANNER, as ground-station tools use
DEFAULT_CONNECT_URL = "udpout:127.0.0.1:18570"
"""The SITL's local tool port (PX4 SITL instance 0's 18570): a ground station keeps 14550."""
DEFAULT_TIMEOUT_S = 10.0
DEFAULT_RETRIES = 5
PROFILE_TICK_S = 0.1
CLOCK_WAIT_S = 3.0
"""How long ``profile play`` waits for the vehicle's clock before falling back to the wall clock."""


class InjectError(RuntimeError):
    """A live injection could not be done (one-line message)."""


def wind_params(speed_m_s: float, from_deg: float) -> tuple[float, float]:
    """(SIM_WIND_SPD, SIM_WIND_DIR) checked and normalised (direction in [0, 360))."""
    if not (math.isfinite(speed_m_s) and 0.0 <= speed_m_s <= 50.0):
        raise InjectError(f"wind speed must be in [0, 50] m/s, got {speed_m_s}")
    if not math.isfinite(from_deg):
        raise InjectError(f"wind direction must be finite, got {from_deg}")
    return float(speed_m_s), float(from_deg) % 360.0


class Injector:
    """What a backend provides (all async; motors 1-based)."""

    async def connect(self) -> None: ...
    async def close(self) -> None: ...
    async def set_param_float(self, name: str, value: float) -> None: ...
    async def motor_failure(self, motor: int, off: bool) -> None: ...

    def vehicle_time_s(self) -> float | None:
        """The vehicle's clock (s since its boot), None if unknown."""
        return None

    async def wait_vehicle_clock(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` for :meth:`vehicle_time_s` to be known; False if it is not."""
        deadline = time.monotonic() + timeout_s
        while self.vehicle_time_s() is None:
            if not self.has_vehicle_clock or time.monotonic() > deadline:
                return False
            await asyncio.sleep(0.01)
        return True

    has_vehicle_clock = False
    """True if the backend reads the vehicle's clock (pymavlink: from its telemetry)."""

    def vehicle_armed(self) -> bool | None:
        return None

    # -- the events ------------------------------------------------------------
    async def motor_efficiency(self, motor: int, efficiency: float) -> None:
        _check_motor(motor)
        if not (math.isfinite(efficiency) and 0.0 <= efficiency <= 1.0):
            raise InjectError(f"efficiency must be in [0, 1] (1 nominal, 0 off), got {efficiency}")
        await self.set_param_float(f"SIM_MOT{motor}_EFF", efficiency)

    async def wind(self, speed_m_s: float, from_deg: float, turbulence_m_s: float | None = None,
                   tau_s: float | None = None) -> None:
        spd, deg = wind_params(speed_m_s, from_deg)
        await self.set_param_float("SIM_WIND_DIR", deg)
        await self.set_param_float("SIM_WIND_SPD", spd)
        if turbulence_m_s is not None:
            if not (math.isfinite(turbulence_m_s) and 0.0 <= turbulence_m_s <= 20.0):
                raise InjectError(f"turbulence must be in [0, 20] m/s, got {turbulence_m_s}")
            await self.set_param_float("SIM_WIND_TURB", turbulence_m_s)
        if tau_s is not None:
            if not (math.isfinite(tau_s) and 0.01 <= tau_s <= 600.0):
                raise InjectError(f"turbulence time constant must be in [0.01, 600] s, got {tau_s}")
            await self.set_param_float("SIM_WIND_TC", tau_s)

    async def __aenter__(self):
        await self.connect()
        return self

    async def __aexit__(self, *exc):
        await self.close()


def _check_motor(motor: int) -> None:
    if not (isinstance(motor, int) and 1 <= motor <= 4):
        raise InjectError(f"motor must be 1..4 (PX4 quad-X numbering), got {motor}")


# --------------------------------------------------------------------------- pymavlink
class PymavlinkInjector(Injector):
    """Injection over a :class:`PymavlinkTransport` (or any transport, for tests)."""

    has_vehicle_clock = True

    def __init__(self, url: str | None = None, *, transport=None, timeout_s: float = DEFAULT_TIMEOUT_S,
                 retries: int = DEFAULT_RETRIES, target_system: int = 0, signing_key: bytes | None = None):
        if transport is None:
            transport = PymavlinkTransport(url or DEFAULT_CONNECT_URL, source_system=GCS_SYSTEM_ID,
                                           source_component=GCS_COMPONENT_ID)
        if signing_key is not None:
            transport.enable_signing(signing_key)
        self.transport = transport
        self.timeout_s = float(timeout_s)
        self.retries = int(retries)
        self.target = target_system or None
        self._armed: bool | None = None
        self._vt: tuple[float, float] | None = None  # (vehicle time s, monotonic s) of the last sample
        self._waiters: list = []
        self._reader: asyncio.Task | None = None
        self._hb_task: asyncio.Task | None = None
        self._found = asyncio.Event()

    async def connect(self) -> None:
        await self.transport.open()
        self._reader = asyncio.create_task(self._read())
        self._hb_task = asyncio.create_task(self._heartbeats())
        try:
            await asyncio.wait_for(self._found.wait(), self.timeout_s)
        except asyncio.TimeoutError:
            await self.close()
            raise InjectError(f"no autopilot heartbeat within {self.timeout_s:g} s") from None

    async def close(self) -> None:
        for task in (self._reader, self._hb_task):
            if task is not None:
                task.cancel()
        await asyncio.gather(*(t for t in (self._reader, self._hb_task) if t is not None), return_exceptions=True)
        self._reader = self._hb_task = None
        await self.transport.close()

    async def _heartbeats(self) -> None:
        hb = M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE, 3)
        while True:
            try:
                self.transport.send_nowait(hb)
            except TransportClosed:
                return
            await asyncio.sleep(1.0)

    async def _read(self) -> None:
        while True:
            try:
                msg = await self.transport.recv()
            except TransportClosed:
                return
            src = (msg.get_srcSystem(), msg.get_srcComponent())
            kind = msg.get_type()
            if kind == "HEARTBEAT" and src[1] == AUTOPILOT_COMPONENT_ID and msg.autopilot != M.MAV_AUTOPILOT_INVALID:
                if self.target is None:
                    self.target = src[0]
                if src[0] == self.target:
                    self._armed = is_armed(msg)
                    self._found.set()
            if self.target is None or src != (self.target, AUTOPILOT_COMPONENT_ID):
                continue
            t_ms = getattr(msg, "time_boot_ms", None)
            if t_ms is not None and kind in ("ATTITUDE", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED",
                                             "SYSTEM_TIME", "GLOBAL_POSITION_INT"):
                self._vt = (t_ms * 1e-3, time.monotonic())
            for pred, fut in list(self._waiters):
                if not fut.done() and pred(msg):
                    fut.set_result(msg)

    def vehicle_time_s(self) -> float | None:
        if self._vt is None:
            return None
        return self._vt[0]

    def vehicle_armed(self) -> bool | None:
        return self._armed

    async def _request(self, send, pred, what: str):
        """Send (and re-send) until a message satisfying ``pred`` arrives."""
        fut = asyncio.get_running_loop().create_future()
        entry = (pred, fut)
        self._waiters.append(entry)
        try:
            per_try = self.timeout_s / self.retries
            for _ in range(self.retries):
                send()
                try:
                    return await asyncio.wait_for(asyncio.shield(fut), per_try)
                except asyncio.TimeoutError:
                    continue
            raise InjectError(f"no answer to {what} within {self.timeout_s:g} s")
        finally:
            self._waiters.remove(entry)

    async def get_param(self, name: str):
        msg = M.MAVLink_param_request_read_message(self.target, AUTOPILOT_COMPONENT_ID, name.encode(), -1)
        pv = await self._request(lambda: self.transport.send_nowait(msg),
                                 lambda m: m.get_type() == "PARAM_VALUE" and param_id_str(m.param_id) == name,
                                 f"reading {name}")
        if pv.param_type == M.MAV_PARAM_TYPE_INT32:
            return decode_param_int(pv.param_value)
        return float(pv.param_value)

    async def _set_param(self, name: str, wire: float, ptype: int, expect) -> None:
        msg = M.MAVLink_param_set_message(self.target, AUTOPILOT_COMPONENT_ID, name.encode(), wire, ptype)
        pv = await self._request(lambda: self.transport.send_nowait(msg),
                                 lambda m: m.get_type() == "PARAM_VALUE" and param_id_str(m.param_id) == name,
                                 f"setting {name}")
        got = decode_param_int(pv.param_value) if pv.param_type == M.MAV_PARAM_TYPE_INT32 else pv.param_value
        if not math.isclose(float(got), float(expect), rel_tol=1e-5, abs_tol=1e-6):
            raise InjectError(f"autopilot refused {name} = {expect:g} (it reports {got:g})")

    async def set_param_float(self, name: str, value: float) -> None:
        await self._set_param(name, float(value), M.MAV_PARAM_TYPE_REAL32, value)

    async def set_param_int(self, name: str, value: int) -> None:
        await self._set_param(name, encode_param_int(int(value)), M.MAV_PARAM_TYPE_INT32, int(value))

    async def motor_failure(self, motor: int, off: bool) -> None:
        _check_motor(motor)
        if not await self.get_param("SYS_FAILURE_EN"):
            raise InjectError("failure injection is disabled on the vehicle (SYS_FAILURE_EN = 0)")
        ftype = FAILURE_TYPE_OFF if off else FAILURE_TYPE_OK
        msg = M.MAVLink_command_long_message(self.target, AUTOPILOT_COMPONENT_ID, M.MAV_CMD_INJECT_FAILURE, 0,
                                             FAILURE_UNIT_SYSTEM_MOTOR, ftype, motor, 0, 0, 0, 0)
        ack = await self._request(lambda: self.transport.send_nowait(msg),
                                  lambda m: (m.get_type() == "COMMAND_ACK" and m.command == M.MAV_CMD_INJECT_FAILURE
                                             and m.target_system in (0, GCS_SYSTEM_ID)),
                                  "MAV_CMD_INJECT_FAILURE")
        if ack.result != M.MAV_RESULT_ACCEPTED:
            raise InjectError(f"autopilot refused MAV_CMD_INJECT_FAILURE (motor {motor} "
                              f"{'off' if off else 'on'}): result {ack.result}")


# --------------------------------------------------------------------------- MAVSDK
class MavsdkInjector(Injector):
    """Injection with MAVSDK 4.1 (``FailureAsync.inject``, ``ParamAsync.set_param_float``)."""

    def __init__(self, url: str | None = None, *, timeout_s: float = DEFAULT_TIMEOUT_S, verbose: bool = False):
        self.url = parse_url(url or DEFAULT_CONNECT_URL).mavsdk()
        self.timeout_s = float(timeout_s)
        self.verbose = verbose
        self._sdk = None
        self._system = None

    async def connect(self) -> None:
        from mavsdk import ComponentType
        from mavsdk.asyncio import Configuration, Mavsdk

        if not self.verbose:
            from mavsdk.logging import log_subscribe

            log_subscribe(lambda level, message, file, line: True)  # keep stdout clean
        self._sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        await self._sdk.add_any_connection(self.url)
        self._system = await self._sdk.first_autopilot(timeout_s=self.timeout_s)
        if self._system is None:
            await self.close()
            raise InjectError(f"MAVSDK found no autopilot on {self.url} within {self.timeout_s:g} s")

    async def close(self) -> None:
        if self._sdk is not None:
            self._sdk.destroy()
            self._sdk = None

    async def set_param_float(self, name: str, value: float) -> None:
        from mavsdk.asyncio.plugins.param import ParamAsync
        from mavsdk.plugins.param import ParamError

        try:
            await asyncio.wait_for(ParamAsync(self._system).set_param_float(name, float(value)), self.timeout_s)
        except (ParamError, asyncio.TimeoutError) as exc:
            raise InjectError(f"MAVSDK could not set {name} = {value:g}: {exc or 'timeout'}") from None

    async def motor_failure(self, motor: int, off: bool) -> None:
        from mavsdk.asyncio.plugins.failure import FailureAsync
        from mavsdk.plugins.failure import FailureError, FailureType, FailureUnit

        _check_motor(motor)
        ftype = FailureType.OFF if off else FailureType.OK
        try:
            await asyncio.wait_for(FailureAsync(self._system).inject(FailureUnit.SYSTEM_MOTOR, ftype, motor),
                                   self.timeout_s)
        except (FailureError, asyncio.TimeoutError) as exc:
            raise InjectError(f"MAVSDK could not inject motor {motor} {'off' if off else 'on'}: "
                              f"{exc or 'timeout'}") from None


def make_injector(url: str, backend: str = "pymavlink", *, timeout_s: float = DEFAULT_TIMEOUT_S,
                  verbose: bool = False, signing_key: bytes | None = None) -> Injector:
    """An injector; ``signing_key``: sign every frame and accept only signed ones (pymavlink backend)."""
    if backend == "pymavlink":
        return PymavlinkInjector(url, timeout_s=timeout_s, signing_key=signing_key)
    if backend == "mavsdk":
        if signing_key is not None:
            raise InjectError("MAVSDK's Python API cannot sign MAVLink: use --backend pymavlink with --signing-key")
        return MavsdkInjector(url, timeout_s=timeout_s, verbose=verbose)
    raise InjectError(f"backend must be pymavlink or mavsdk, got {backend!r}")


# --------------------------------------------------------------------------- profiles
def profile_end_s(events) -> float:
    """Time after which the timeline changes nothing more."""
    end = 0.0
    for ev in events:
        end = max(end, ev.t_s + float(getattr(ev, "ramp_s", 0.0) or 0.0)
                  + float(getattr(ev, "duration_s", 0.0) if ev.type == "gust" else 0.0))
    return end


def profile_state(events, t: float) -> dict:
    """What the vehicle's parameters / failures should be at profile time ``t``."""
    rotor = [e for e in events if e.type == "rotor"]
    eff = efficiencies_at(rotor, t)
    off = [False] * 4
    for ev in events:
        if ev.t_s > t:
            break
        if ev.type in ("motor_off", "motor_on"):
            off[ev.motor - 1] = ev.type == "motor_off"
    ws = wind_at(events, t)
    speed, from_deg = horizontal_wind(np.asarray(ws.mean_ned_m_s) + np.asarray(ws.gust_ned_m_s))
    return {"eff": [float(x) for x in eff], "off": off, "wind": (speed, from_deg),
            "turb": (float(ws.turbulence_m_s), float(ws.turbulence_tau_s))}


async def play_profile(events, injector: Injector, *, start: str = "now", delay_s: float = 0.0,
                       say=None, tick_s: float = PROFILE_TICK_S, wall_timeout_s: float | None = None) -> int:
    """Play a scenario timeline live. Returns the number of MAVLink updates sent.

    ``start``: ``now`` (profile t = 0 when play starts) or ``arm`` (when the
    vehicle is first seen armed), plus ``delay_s``. Time is the vehicle's
    clock when the backend knows it, else the wall clock.
    """
    say = say or (lambda text: print(text, file=sys.stderr, flush=True))
    events = tuple(sorted(events, key=lambda e: e.t_s))
    for ev in events:
        if ev.type == "payload":
            say(f"t={ev.t_s:g}s payload event cannot be sent over MAVLink: skipped")
        if ev.type in ("wind", "gust"):
            vec = getattr(ev, "mean_ned_m_s", None) or getattr(ev, "amplitude_ned_m_s", None)
            if vec is not None and abs(vec[2]) > 1e-9:
                say(f"t={ev.t_s:g}s vertical wind component dropped (SIM_WIND_* are horizontal)")
    wall0 = time.monotonic()

    def now() -> float:
        vt = injector.vehicle_time_s()
        return vt if vt is not None else time.monotonic() - wall0

    if start == "arm":
        while not injector.vehicle_armed():
            if wall_timeout_s is not None and time.monotonic() - wall0 > wall_timeout_s:
                raise InjectError("vehicle not armed within the timeout")
            await asyncio.sleep(0.05)
    elif start != "now":
        raise InjectError(f"start must be 'now' or 'arm', got {start!r}")
    await injector.wait_vehicle_clock(CLOCK_WAIT_S)  # profile time on the vehicle's clock when it has one
    t0 = now() + delay_s
    end = profile_end_s(events)
    sent = 0
    cur = profile_state((), 0.0)  # the nominal state: only changes are sent
    say(f"{len(events)} events over {end:g} s (vehicle clock: {injector.vehicle_time_s() is not None})")
    times = sorted({ev.t_s for ev in events})
    next_t = 0.0
    t_prev = -math.inf

    async def apply(want: dict) -> int:
        n = 0
        for i in range(4):
            if abs(want["eff"][i] - cur["eff"][i]) > 1e-4:
                await injector.motor_efficiency(i + 1, want["eff"][i])
                n += 1
            if want["off"][i] != cur["off"][i]:
                await injector.motor_failure(i + 1, want["off"][i])
                n += 1
        if want["turb"] != cur["turb"]:
            if want["turb"][0] != cur["turb"][0]:
                await injector.set_param_float("SIM_WIND_TURB", min(want["turb"][0], 20.0))
                n += 1
            await injector.set_param_float("SIM_WIND_TC", min(max(want["turb"][1], 0.01), 600.0))
            n += 1
        (s1, d1), (s0, d0) = want["wind"], cur["wind"]
        if abs(s1 - s0) > 1e-3 or (s1 > 1e-3 and abs((d1 - d0 + 180.0) % 360.0 - 180.0) > 0.1):
            await injector.wind(s1, d1)
            n += 2
        return n

    while True:
        t = now() - t0
        if t >= next_t:
            upcoming = [x for x in times if x > t + 1e-9]
            next_t = min([t + tick_s] + upcoming[:1])
            # every event instant crossed since the last tick, then now: a late tick (a slow start, a
            # stalled loop) still sends an off/on pair that both fell between two ticks
            for tc in [x for x in times if t_prev < x <= t] + [t]:
                want = profile_state(events, tc)
                sent += await apply(want)
                if want != cur:
                    (s1, d1) = want["wind"]
                    say(f"t={tc:6.2f}s eff={np.round(want['eff'], 3).tolist()} off={want['off']} "
                        f"wind={s1:.2f} m/s from {d1:.0f} deg")
                cur = want
            t_prev = t
            if t > end:
                return sent
        if wall_timeout_s is not None and time.monotonic() - wall0 > wall_timeout_s:
            raise InjectError(f"profile did not finish within {wall_timeout_s:g} s of wall time")
        await asyncio.sleep(tick_s if injector.vehicle_time_s() is None else min(tick_s, 0.02))
