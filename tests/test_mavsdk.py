"""MAVSDK 4.1 (the ctypes ``libcmavsdk`` build) against the SITL vehicle over loopback UDP.

Uses the URL pair documented in INTERFACES §2: vehicle ``udpout:127.0.0.1:P``,
MAVSDK ``udpin://127.0.0.1:P``. The SITL runs in a background thread in real time.
"""

from __future__ import annotations

import asyncio
import contextlib
import math

import pytest

from pmrac_mav.config.vehicle import load_vehicle
from pmrac_mav.link.transport import free_udp_port
from sitl.mavlink_vehicle import SitlThread, build_sitl

mavsdk = pytest.importorskip("mavsdk")
from mavsdk import ComponentType  # noqa: E402
from mavsdk.asyncio import Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.failure import FailureAsync  # noqa: E402
from mavsdk.asyncio.plugins.param import ParamAsync  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync  # noqa: E402
from mavsdk.plugins.failure import FailureError, FailureType, FailureUnit  # noqa: E402
from mavsdk.plugins.telemetry import FlightMode  # noqa: E402

TIMEOUT_S = 30.0  # generous: a slow CI machine


async def first(agen, pred=lambda v: True, timeout_s: float = TIMEOUT_S):
    """First value of a MAVSDK subscription that satisfies ``pred``; the subscription is closed."""
    async def _get():
        async with contextlib.aclosing(agen) as gen:
            async for value in gen:
                if pred(value):
                    return value
    return await asyncio.wait_for(_get(), timeout_s)


async def within(coro, timeout_s: float = TIMEOUT_S):
    return await asyncio.wait_for(coro, timeout_s)


async def until(pred, timeout_s: float = TIMEOUT_S) -> None:
    async def _poll():
        while not pred():
            await asyncio.sleep(0.05)
    await asyncio.wait_for(_poll(), timeout_s)


@contextlib.asynccontextmanager
async def ground_station(port: int):
    """MAVSDK as a ground station on ``udpin://127.0.0.1:port``; yields the first autopilot."""
    async with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as sdk:
        await sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        vehicle = await sdk.first_autopilot(timeout_s=TIMEOUT_S)
        assert vehicle is not None
        yield vehicle


@pytest.fixture
def sitl_udp():
    port = free_udp_port()
    sitl = build_sitl(vehicle=load_vehicle("configs/vehicles/px4_sih_quadx.toml"))
    sitl.open([f"udpout:127.0.0.1:{port}"])
    with SitlThread(sitl):
        yield sitl, port


async def test_mavsdk_connects_reads_telemetry_arms_and_injects_a_motor_failure(sitl_udp):
    sitl, port = sitl_udp
    async with ground_station(port) as vehicle:
        tel = TelemetryAsync(vehicle)

        pv = await first(tel.subscribe_position_velocity_ned(), lambda v: math.isfinite(v.position.down_m))
        assert abs(pv.position.down_m) < 0.05 and abs(pv.velocity.north_m_s) < 0.05
        att = await first(tel.subscribe_attitude_euler(), lambda a: math.isfinite(a.roll_deg))
        assert abs(att.roll_deg) < 1.0 and abs(att.pitch_deg) < 1.0
        q = await first(tel.subscribe_attitude_quaternion(), lambda a: math.isfinite(a.w))
        assert q.w == pytest.approx(1.0, abs=1e-3)
        assert await first(tel.subscribe_armed()) is False
        assert await first(tel.subscribe_flight_mode()) == FlightMode.HOLD
        # ready to fly as a ground station sees it: SYS_STATUS health bits, GPS fix, battery
        health = await first(tel.subscribe_health(), lambda h: h.is_armable)
        assert health.is_global_position_ok and health.is_local_position_ok and health.is_home_position_ok
        gps = await first(tel.subscribe_gps_info())
        assert gps.num_satellites >= 6 and gps.fix_type.name == "FIX_3D"
        bat = await first(tel.subscribe_battery(), lambda b: math.isfinite(b.voltage_v) and b.voltage_v > 0)
        assert bat.voltage_v == pytest.approx(16.2, abs=0.01) and bat.remaining_percent == pytest.approx(100.0)

        await within(ActionAsync(vehicle).arm())
        assert await first(tel.subscribe_armed(), lambda a: a) is True
        assert sitl.armed

        # MAVSDK's failure plugin reads SYS_FAILURE_EN (INT32, bytewise) before injecting
        fail = FailureAsync(vehicle)
        await within(fail.inject(FailureUnit.SYSTEM_MOTOR, FailureType.OFF, 3))
        assert sitl.plant.efficiency[2] == 0.0 and sitl.plant.efficiency[0] == 1.0
        await within(fail.inject(FailureUnit.SYSTEM_MOTOR, FailureType.OK, 3))
        assert sitl.plant.efficiency[2] == 1.0
        with pytest.raises(FailureError):  # only OFF / OK are simulated
            await within(fail.inject(FailureUnit.SYSTEM_MOTOR, FailureType.STUCK, 1))


async def test_mavsdk_param_round_trip_int32_and_float(sitl_udp):
    sitl, port = sitl_udp
    async with ground_station(port) as vehicle:
        par = ParamAsync(vehicle)
        assert await within(par.get_param_int("SYS_FAILURE_EN")) == 1
        assert await within(par.get_param_float("COM_OF_LOSS_T")) == pytest.approx(1.0)
        await within(par.set_param_int("SIM_ENGINE_FAIL", 4))
        assert sitl.params["SIM_ENGINE_FAIL"] == 4
        assert await within(par.get_param_int("SIM_ENGINE_FAIL")) == 4
        await within(par.set_param_float("SIM_ENGINE_MUL", 0.5))
        assert sitl.plant.efficiency[2] == pytest.approx(0.5)
        await within(par.set_param_float("SIM_MOT1_EFF", 0.8))
        assert sitl.plant.efficiency[0] == pytest.approx(0.8)

        await within(par.set_param_int("SYS_FAILURE_EN", 0))
        with pytest.raises(FailureError):  # MAVSDK refuses: failure injection disabled
            await within(FailureAsync(vehicle).inject(FailureUnit.SYSTEM_MOTOR, FailureType.OFF, 1))
        assert sitl.plant.efficiency[1] == 1.0


async def test_mavsdk_offboard_actuator_control_needs_a_stream_first(sitl_udp):
    from mavsdk.asyncio.plugins.offboard import OffboardAsync
    from mavsdk.plugins.offboard import ActuatorControl, ActuatorControlGroup, OffboardError

    sitl, port = sitl_udp
    async with ground_station(port) as vehicle:
        off = OffboardAsync(vehicle)
        controls = ActuatorControl([ActuatorControlGroup([0.2, 0.2, 0.2, 0.2, 0.0, 0.0, 0.0, 0.0])])
        await within(off.set_actuator_control(controls))  # MAVSDK streams it from now on (20 Hz)
        with pytest.raises(OffboardError):  # like PX4: no OFFBOARD before the stream is established
            await within(off.start())
        t0 = sitl.t_s
        await until(lambda: sitl.t_s > t0 + 1.0)  # one second of stream (simulated time)
        await within(off.start())
        assert await first(TelemetryAsync(vehicle).subscribe_flight_mode(), lambda m: m == FlightMode.OFFBOARD)
        await within(ActionAsync(vehicle).arm())
        await until(lambda: sitl.stats["sp_applied"] > 0)
        assert sitl.motor_cmd.tolist() == pytest.approx([0.2] * 4)
