"""Scenario files: bundled ones load, malformed ones fail with file, key and range."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pmrac_mav.config.schema import ConfigError
from pmrac_mav.config.scenario import (
    EVENT_TYPES,
    REFERENCE_KINDS,
    RotorEvent,
    WindEvent,
    describe_scenario_schema,
    load_scenario,
    scenario_from_dict,
    wind_mean_ned,
)
from pmrac_mav.model.timeline import efficiencies_at, gust_ned, payload_at, wind_at

from conftest import ROOT
SCENARIOS = ROOT / "configs" / "scenarios"
VEHICLE = ROOT / "configs" / "vehicles" / "px4_sih_quadx.toml"
BUNDLED = sorted(SCENARIOS.glob("*.toml"))

BASE = f"""
name = "t"
duration_s = 20.0
vehicle = "{VEHICLE.as_posix()}"
[initial]
position_ned_m = [0.0, 0.0, -2.0]
[reference]
kind = "hover"
position_ned_m = [0.0, 0.0, -2.0]
"""


def top(*lines: str) -> str:
    """BASE with extra top-level keys (before the first table)."""
    return BASE.replace('name = "t"\n', 'name = "t"\n' + "".join(f"{ln}\n" for ln in lines))


def write(tmp_path: Path, text: str, name: str = "bad.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def load_text(tmp_path: Path, text: str, name: str = "bad.toml"):
    return load_scenario(write(tmp_path, text, name))


def expect_error(tmp_path: Path, text: str, key: str, *fragments: str) -> ConfigError:
    p = write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_scenario(p)
    err = info.value
    msg = str(err)
    assert msg.startswith(f"{p}: {key}: "), msg
    assert err.key == key
    for frag in fragments:
        assert frag in msg, msg
    return err


def event(body: str) -> str:
    return BASE + "\n[[events]]\n" + body + "\n"


def expect_event_error(tmp_path: Path, body: str, key: str, *fragments: str) -> ConfigError:
    """:func:`expect_error` for the base scenario with one ``[[events]]`` table ``body``."""
    return expect_error(tmp_path, event(body), key, *fragments)


# --------------------------------------------------------------------------- bundled files
def test_bundled_set_is_complete():
    names = {p.stem for p in BUNDLED}
    assert {
        "hover", "step_north", "step_down", "figure8", "waypoints",
        "thesis_uniform_degradation", "thesis_rotor3_severe", "thesis_rotor3_wind",
        "thesis_all_wind", "rotor3_half", "long_turbulent_hover",
    } <= names


@pytest.mark.parametrize("path", BUNDLED, ids=[p.stem for p in BUNDLED])
def test_bundled_scenarios_load(path):
    s = load_scenario(path)
    assert s.name == path.stem
    assert s.description
    assert s.vehicle.mass_kg == 1.0 and s.vehicle.thrust_max_n == 5.0
    assert s.vehicle_path == VEHICLE.resolve()
    assert s.file == path.resolve()
    assert all(0.0 <= e.t_s <= s.duration_s for e in s.events)
    assert [e.t_s for e in s.events] == sorted(e.t_s for e in s.events)
    assert s.physics_rate_hz == 1000.0 and s.inner_decimation == 2 and s.outer_decimation == 10
    # reference starts where the vehicle starts (no step at t = 0)
    p0, v0, a0, _ = s.trajectory().at(0.0)
    np.testing.assert_allclose(p0, s.initial.position_ned_m, atol=1e-12)
    np.testing.assert_allclose(v0, 0.0, atol=1e-12)
    np.testing.assert_allclose(a0, 0.0, atol=1e-12)


@pytest.mark.parametrize("name", ["thesis_uniform_degradation", "thesis_rotor3_severe",
                                  "thesis_rotor3_wind", "thesis_all_wind"])
def test_thesis_scenarios_hover_60s(name):
    s = load_scenario(SCENARIOS / f"{name}.toml")
    assert s.duration_s == 60.0
    assert s.reference.kind == "hover"
    assert s.reference.position_ned_m == (0.0, 0.0, -2.0)
    assert s.initial.on_ground is False
    assert min(e.t_s for e in s.events) >= 10.0  # after the vehicle has settled


def test_thesis_magnitudes():
    s = load_scenario(SCENARIOS / "thesis_uniform_degradation.toml")
    np.testing.assert_allclose(efficiencies_at(s.events, 9.99), [1, 1, 1, 1])
    np.testing.assert_allclose(efficiencies_at(s.events, 10.0), [0.8] * 4)

    s = load_scenario(SCENARIOS / "thesis_rotor3_severe.toml")
    np.testing.assert_allclose(efficiencies_at(s.events, 30.0), [1, 1, 0.6, 1])

    s = load_scenario(SCENARIOS / "thesis_rotor3_wind.toml")
    np.testing.assert_allclose(wind_at(s.events, 5.0).mean_ned_m_s, [0, 0, 0])
    np.testing.assert_allclose(wind_at(s.events, 10.0).mean_ned_m_s, [0, 3, 0], atol=1e-12)
    np.testing.assert_allclose(efficiencies_at(s.events, 24.9), [1, 1, 1, 1])
    np.testing.assert_allclose(efficiencies_at(s.events, 25.0), [1, 1, 0.8, 1])

    s = load_scenario(SCENARIOS / "thesis_all_wind.toml")
    np.testing.assert_allclose(wind_at(s.events, 20.0).mean_ned_m_s, [0, 5, 0], atol=1e-12)
    np.testing.assert_allclose(efficiencies_at(s.events, 30.0), [0.8] * 4)

    s = load_scenario(SCENARIOS / "rotor3_half.toml")
    assert s.duration_s == 40.0
    np.testing.assert_allclose(efficiencies_at(s.events, 10.0), [1, 1, 0.5, 1])

    s = load_scenario(SCENARIOS / "long_turbulent_hover.toml")
    assert s.duration_s == 600.0
    w = wind_at(s.events, 100.0)
    np.testing.assert_allclose(w.mean_ned_m_s, [0, 2, 0], atol=1e-12)
    assert w.turbulence_m_s == 0.5 and w.turbulence_tau_s == 2.0


def test_step_scenarios():
    for name, step in (("step_north", (1.0, 0.0, 0.0)), ("step_down", (0.0, 0.0, 1.0))):
        s = load_scenario(SCENARIOS / f"{name}.toml")
        assert s.duration_s == 10.0 and s.reference.kind == "step"
        assert s.reference.step_t_s == 2.0 and s.reference.step_ned_m == step
        tr = s.trajectory()
        np.testing.assert_allclose(tr.at(1.999)[0], [0, 0, -2])
        np.testing.assert_allclose(tr.at(2.0)[0], np.add([0, 0, -2], step))
        np.testing.assert_allclose(tr.at(2.0)[1], 0.0)


def test_default_sensors_and_crash():
    s = load_scenario(SCENARIOS / "hover.toml")
    assert s.sensors.enabled and s.sensors.position.noise == 0.005
    assert s.crash.max_tilt_deg == 80.0 and s.crash.max_pos_err_m == 5.0
    assert s.crash.max_touchdown_speed_m_s == 2.0
    assert s.controller_path is None


# --------------------------------------------------------------------------- malformed files
def test_unknown_top_level_key(tmp_path):
    expect_error(tmp_path, top("durration_s = 5.0"), "durration_s", "unknown key", "duration_s")


def test_unknown_nested_key(tmp_path):
    text = BASE.replace("[initial]\n", "[initial]\nyaw_rate = 1.0\n")
    expect_error(tmp_path, text, "initial.yaw_rate", "unknown key", "position_ned_m")
    expect_error(tmp_path, BASE + "[crash]\nmax_tilt = 30.0\n", "crash.max_tilt", "unknown key")
    expect_error(tmp_path, BASE + "[sensors.position]\nnoize = 0.1\n",
                 "sensors.position.noize", "unknown key")


def test_out_of_range(tmp_path):
    expect_error(tmp_path, BASE.replace("duration_s = 20.0", "duration_s = 0.0"),
                 "duration_s", "out of range", "[0.1, 3600] s")
    expect_error(tmp_path, top("physics_rate_hz = 50.0"), "physics_rate_hz", "[100, 10000] Hz")
    expect_error(tmp_path, top("seed = -1"), "seed", "out of range", ">= 0")
    expect_error(tmp_path, BASE + "[crash]\nmax_tilt_deg = 200.0\n", "crash.max_tilt_deg",
                 "[5, 180] deg")
    expect_error(tmp_path, BASE + "[sensors.rates]\nnoise = -0.1\n", "sensors.rates.noise", "[0, 10]")


def test_wrong_type(tmp_path):
    expect_error(tmp_path, BASE.replace("duration_s = 20.0", 'duration_s = "20"'),
                 "duration_s", "expected a number", "[0.1, 3600] s")
    expect_error(tmp_path, top("seed = 1.5"), "seed", "expected an integer")
    text = BASE.replace("[initial]\n", "[initial]\non_ground = 1\n")
    expect_error(tmp_path, text, "initial.on_ground", "expected true or false")
    text = BASE.replace("position_ned_m = [0.0, 0.0, -2.0]\n[reference]",
                        "position_ned_m = [0.0, -2.0]\n[reference]")
    expect_error(tmp_path, text, "initial.position_ned_m", "expected 3 values")
    expect_error(tmp_path, top("events = 3"), "events", "array of tables")


def test_missing_required(tmp_path):
    text = BASE.replace("duration_s = 20.0\n", "")
    expect_error(tmp_path, text, "duration_s", "required key is missing")
    text = BASE.split("[reference]")[0]
    expect_error(tmp_path, text, "reference", "required key is missing")


def test_malformed_toml(tmp_path):
    expect_error(tmp_path, BASE + "[[events]\nt_s = 1\n", "<toml>", "malformed TOML")


def test_missing_scenario_file(tmp_path):
    with pytest.raises(ConfigError) as info:
        load_scenario(tmp_path / "nope.toml")
    assert info.value.key == "<file>" and "no such file" in str(info.value)


def test_missing_vehicle_file(tmp_path):
    text = BASE.replace(f'vehicle = "{VEHICLE.as_posix()}"', 'vehicle = "../vehicles/nope.toml"')
    err = expect_error(tmp_path, text, "vehicle", "nope.toml", "no such file")
    assert err.file.endswith("bad.toml")


def test_vehicle_relative_to_scenario_dir(tmp_path):
    sub = tmp_path / "scenarios"
    sub.mkdir()
    (tmp_path / "vehicles").mkdir()
    (tmp_path / "vehicles" / "v.toml").write_text(VEHICLE.read_text())
    text = BASE.replace(f'vehicle = "{VEHICLE.as_posix()}"', 'vehicle = "../vehicles/v.toml"')
    s = load_text(sub, text, "ok.toml")
    assert s.vehicle_path == (tmp_path / "vehicles" / "v.toml").resolve()


def test_bad_vehicle_file_contents(tmp_path):
    bad = tmp_path / "v.toml"
    bad.write_text(VEHICLE.read_text().replace("mass_kg = 1.0", "mass_kg = -1.0"))
    text = BASE.replace(f'vehicle = "{VEHICLE.as_posix()}"', f'vehicle = "{bad.as_posix()}"')
    expect_error(tmp_path, text, "vehicle", "mass_kg", "out of range", "[0.05, 100] kg")
    expect_error(tmp_path, BASE.replace(f'vehicle = "{VEHICLE.as_posix()}"', "vehicle = 3"),
                 "vehicle", "path", "table")


def test_inline_vehicle(tmp_path):
    from pmrac_mav.config.schema import tomllib  # tomllib, or tomli on Python 3.10

    vdata = tomllib.loads(VEHICLE.read_text())
    data = tomllib.loads(BASE)
    data["vehicle"] = vdata
    s = scenario_from_dict(data, file=tmp_path / "inline.toml")
    assert s.vehicle.mass_kg == 1.0 and s.vehicle_path is None and s.name == "t"
    bad = dict(vdata, mass_kg=500.0)
    with pytest.raises(ConfigError) as info:
        scenario_from_dict(dict(data, vehicle=bad), file="inline.toml")
    assert str(info.value).startswith("inline.toml: vehicle.mass_kg: ")
    assert "[0.05, 100] kg" in str(info.value)
    too_heavy = dict(vdata, mass_kg=2.0)  # hover would need 98 % of total thrust
    with pytest.raises(ConfigError) as info:
        scenario_from_dict(dict(data, vehicle=too_heavy), file="inline.toml")
    assert info.value.key == "vehicle.thrust_max_n"


def test_controller_path(tmp_path):
    (tmp_path / "gains.toml").write_text("# gains\n")
    s = load_text(tmp_path, top('controller = "gains.toml"'), "ok.toml")
    assert s.controller_path == (tmp_path / "gains.toml").resolve()
    expect_error(tmp_path, top('controller = "missing.toml"'), "controller", "no such file")


def test_bad_event_type(tmp_path):
    expect_event_error(tmp_path, 't_s = 1.0\ntype = "explode"', "events[0].type",
                       "'explode' is not one of", "rotor", "motor_off", "wind", "gust", "payload")
    expect_event_error(tmp_path, "t_s = 1.0", "events[0].type", "required key is missing")


def test_motor_out_of_range(tmp_path):
    expect_event_error(tmp_path, 't_s = 1.0\ntype = "rotor"\nmotor = 5\nefficiency = 0.8',
                       "events[0].motor", "value 5 out of range", "[1, 4]")
    expect_event_error(tmp_path, 't_s = 1.0\ntype = "motor_off"\nmotor = 0',
                       "events[0].motor", "[1, 4]")


def test_efficiency_out_of_range(tmp_path):
    expect_event_error(tmp_path, 't_s = 1.0\ntype = "rotor"\nmotor = 3\nefficiency = 1.5',
                       "events[0].efficiency", "value 1.5 out of range", "[0, 1]")


def test_event_index_in_key(tmp_path):
    body = ('t_s = 1.0\ntype = "rotor"\nmotor = 3\nefficiency = 0.8\n'
            '[[events]]\nt_s = 2.0\ntype = "rotor"\nmotor = 3\nefficiency = 0.8\nramp_s = -1.0')
    expect_event_error(tmp_path, body, "events[1].ramp_s", "out of range", "[0, 600] s")


def test_event_key_of_other_type(tmp_path):
    body = 't_s = 1.0\ntype = "wind"\nspeed_m_s = 3.0\nfrom_deg = 270.0\nefficiency = 0.8'
    expect_event_error(tmp_path, body, "events[0].efficiency",
                       "unknown key for a 'wind' event", "from_deg", "turbulence_m_s")
    expect_event_error(tmp_path, 't_s = 1.0\ntype = "motor_off"\nmotor = 1\nefficiency = 0.0',
                       "events[0].efficiency", "unknown key for a 'motor_off' event")


def test_event_after_end(tmp_path):
    expect_event_error(tmp_path, 't_s = 25.0\ntype = "motor_off"\nmotor = 1',
                       "events[0].t_s", "after the end", "duration_s = 20")
    expect_event_error(tmp_path, 't_s = -1.0\ntype = "motor_off"\nmotor = 1',
                       "events[0].t_s", "out of range", "[0, 3600] s")


def test_wind_event_forms(tmp_path):
    expect_event_error(tmp_path, 't_s = 1.0\ntype = "wind"\nspeed_m_s = 3.0',
                       "events[0].from_deg", "speed_m_s", "[0, 360] deg")
    expect_event_error(tmp_path, 't_s = 1.0\ntype = "wind"', "events[0].mean_ned_m_s", "speed_m_s")
    body = 't_s = 1.0\ntype = "wind"\nspeed_m_s = 3.0\nfrom_deg = 270.0\nmean_ned_m_s = [0.0, 3.0, 0.0]'
    expect_event_error(tmp_path, body, "events[0].mean_ned_m_s", "not both")
    expect_event_error(tmp_path, 't_s = 1.0\ntype = "wind"\nspeed_m_s = 3.0\nfrom_deg = 400.0',
                       "events[0].from_deg", "[0, 360] deg")
    s = load_text(tmp_path, event('t_s = 1.0\ntype = "wind"\nmean_ned_m_s = [1.0, -2.0, 0.5]'), "ok.toml")
    np.testing.assert_allclose(wind_mean_ned(s.events[0]), [1.0, -2.0, 0.5])


def test_events_sorted_stably(tmp_path):
    body = ('t_s = 5.0\ntype = "rotor"\nmotor = 2\nefficiency = 0.7\n'
            '[[events]]\nt_s = 1.0\ntype = "motor_off"\nmotor = 4\n'
            '[[events]]\nt_s = 5.0\ntype = "rotor"\nmotor = 2\nefficiency = 0.9\n')
    s = load_text(tmp_path, event(body), "ok.toml")
    assert [(e.t_s, e.type) for e in s.events] == [(1.0, "motor_off"), (5.0, "rotor"), (5.0, "rotor")]
    assert [getattr(e, "efficiency", None) for e in s.events] == [None, 0.7, 0.9]
    # same-time events apply in file order: the later one wins
    np.testing.assert_allclose(efficiencies_at(s.events, 6.0), [1.0, 0.9, 1.0, 0.0])
    assert isinstance(s.events[1], RotorEvent) and s.events[1].index == 1


def test_controller_rates(tmp_path):
    expect_error(tmp_path, BASE + "[controller_rates]\ninner_hz = 300.0\n",
                 "controller_rates.inner_hz", "physics_rate_hz / n", "1000 Hz")
    expect_error(tmp_path, top("physics_rate_hz = 400.0") + "[controller_rates]\ninner_hz = 500.0\n",
                 "controller_rates.inner_hz", "<= physics_rate_hz = 400 Hz")
    expect_error(tmp_path, BASE + "[controller_rates]\ninner_hz = 100.0\nouter_hz = 200.0\n",
                 "controller_rates.outer_hz", "inner_hz")
    expect_error(tmp_path, BASE + "[controller_rates]\ninner_hz = 10.0\n",
                 "controller_rates.inner_hz", "[50, 10000] Hz")
    s = load_text(tmp_path, top("physics_rate_hz = 2000.0") + "[controller_rates]\n"
                  "inner_hz = 1000.0\nouter_hz = 250.0\n", "ok.toml")
    assert s.inner_decimation == 2 and s.outer_decimation == 8 and s.n_steps == 40000


def test_reference_errors(tmp_path):
    text = BASE.replace('kind = "hover"', 'kind = "spiral"')
    expect_error(tmp_path, text, "reference.kind", "'spiral' is not one of", "figure8", "circle")
    text = BASE.replace('kind = "hover"', 'kind = "hover"\nradius_m = 2.0')
    expect_error(tmp_path, text, "reference.radius_m", "unknown key for a 'hover' reference")
    text = BASE.replace("[reference]\nkind = \"hover\"\nposition_ned_m = [0.0, 0.0, -2.0]",
                        "[reference]\nkind = \"hover\"\nposition_ned_m = [0.0, 0.0, 1.0]")
    expect_error(tmp_path, text, "reference.position_ned_m", "below the ground")
    wps = BASE.split("[reference]")[0] + """
[reference]
kind = "waypoints"
[[reference.waypoints]]
position_ned_m = [0.0, 0.0, -2.0]
time_s = 0.0
[[reference.waypoints]]
position_ned_m = [1.0, 0.0, -2.0]
time_s = 3.0
[[reference.waypoints]]
position_ned_m = [1.0, 1.0, -2.0]
time_s = 3.0
"""
    expect_error(tmp_path, wps, "reference.waypoints[2].time_s", "strictly increasing", "> 3 s")
    expect_error(tmp_path, wps.replace("time_s = 3.0\n[[reference.waypoints]]\nposition_ned_m = [1.0, 1.0",
                                       "time_s = 3.0\n[[reference.waypoints]]\nspeed = 1.0\nposition_ned_m = [1.0, 1.0"),
                 "reference.waypoints[2].speed", "unknown key")
    fig = BASE.split("[reference]")[0] + """
[reference]
kind = "figure8"
center_ned_m = [0.0, 0.0, -2.0]
amplitude_m = 2.0
period_s = 0.5
"""
    expect_error(tmp_path, fig, "reference.period_s", "[1, 3600] s")
    step = BASE.split("[reference]")[0] + """
[reference]
kind = "step"
position_ned_m = [0.0, 0.0, -2.0]
step_ned_m = [1.0, 0.0, 0.0]
step_t_s = 30.0
"""
    expect_error(tmp_path, step, "reference.step_t_s", "duration_s = 20")


def test_initial_on_ground_checks(tmp_path):
    text = BASE.replace("[initial]\n", "[initial]\non_ground = true\n")
    expect_error(tmp_path, text, "initial.position_ned_m", "on_ground", "ground plane")
    text = BASE.replace("position_ned_m = [0.0, 0.0, -2.0]\n[reference]",
                        "position_ned_m = [0.0, 0.0, 0.0]\non_ground = true\n"
                        "velocity_ned_m_s = [0.0, 0.0, 1.0]\n[reference]")
    expect_error(tmp_path, text, "initial.velocity_ned_m_s", "zero")
    s = load_scenario(SCENARIOS / "takeoff_hover.toml")
    assert s.initial.on_ground and s.reference_start_s == 5.0


# --------------------------------------------------------------------------- timeline semantics
def _wind(t_s=0.0, **kw) -> WindEvent:
    return WindEvent(t_s=t_s, **kw)


@pytest.mark.parametrize("from_deg, expected", [
    (270.0, [0.0, 1.0, 0.0]),   # from the West: blows towards East
    (90.0, [0.0, -1.0, 0.0]),   # from the East: towards West
    (0.0, [-1.0, 0.0, 0.0]),    # from the North: towards South
    (180.0, [1.0, 0.0, 0.0]),   # from the South: towards North
    (225.0, [np.sqrt(0.5), np.sqrt(0.5), 0.0]),  # from the South-West: towards North-East
])
def test_wind_direction_convention(from_deg, expected):
    w = wind_mean_ned(_wind(speed_m_s=3.0, from_deg=from_deg))
    np.testing.assert_allclose(w, 3.0 * np.array(expected), atol=1e-12)


def test_wind_from_270_is_plus_east_exactly():
    w = wind_mean_ned(_wind(speed_m_s=3.0, from_deg=270.0))
    assert w[1] == 3.0 and w[0] == 0.0 and w[2] == 0.0


def test_efficiency_ramp_and_motor_off_on():
    evs = (
        RotorEvent(t_s=1.0, motor=1, efficiency=0.5, ramp_s=2.0),
        EVENT_TYPES["motor_off"](t_s=4.0, motor=1),
        RotorEvent(t_s=5.0, motor=1, efficiency=0.7),
        EVENT_TYPES["motor_on"](t_s=6.0, motor=1),
        RotorEvent(t_s=7.0, motor=2, efficiency=0.0, ramp_s=1.0),
        RotorEvent(t_s=7.5, motor=2, efficiency=1.0, ramp_s=1.0),
    )
    lam = lambda t: efficiencies_at(evs, t)  # noqa: E731
    np.testing.assert_allclose(lam(0.5), [1, 1, 1, 1])
    np.testing.assert_allclose(lam(2.0)[0], 0.75)
    np.testing.assert_allclose(lam(3.5)[0], 0.5)
    np.testing.assert_allclose(lam(4.5)[0], 0.0)
    np.testing.assert_allclose(lam(5.5)[0], 0.0)    # still off
    np.testing.assert_allclose(lam(6.0)[0], 0.7)    # on again at the commanded value
    np.testing.assert_allclose(lam(7.5)[1], 0.5)    # mid ramp down
    np.testing.assert_allclose(lam(8.0)[1], 0.75)   # ramps up from 0.5
    np.testing.assert_allclose(lam(9.0)[1], 1.0)


def test_wind_ramp_gust_payload():
    gust_cls, payload_cls = EVENT_TYPES["gust"], EVENT_TYPES["payload"]
    evs = (
        _wind(t_s=1.0, speed_m_s=2.0, from_deg=270.0, ramp_s=2.0, turbulence_m_s=0.3),
        gust_cls(t_s=4.0, amplitude_ned_m_s=(0.0, 0.0, -2.0), duration_s=2.0),
        payload_cls(t_s=5.0, mass_kg=0.2, inertia_kg_m2=(0.001, 0.001, 0.002)),
        _wind(t_s=8.0, mean_ned_m_s=(1.0, 0.0, 0.0)),
        payload_cls(t_s=9.0, mass_kg=0.0),
    )
    w = wind_at(evs, 0.5)
    np.testing.assert_allclose(w.mean_ned_m_s, 0.0)
    assert w.turbulence_m_s == 0.0
    w = wind_at(evs, 2.0)
    np.testing.assert_allclose(w.mean_ned_m_s, [0, 1.0, 0], atol=1e-12)
    assert w.turbulence_m_s == 0.3 and w.turbulence_tau_s == 2.0
    w = wind_at(evs, 5.0)   # gust peak
    np.testing.assert_allclose(w.gust_ned_m_s, [0, 0, -2.0], atol=1e-12)
    np.testing.assert_allclose(wind_at(evs, 4.0).gust_ned_m_s, 0.0, atol=1e-12)
    np.testing.assert_allclose(wind_at(evs, 6.5).gust_ned_m_s, 0.0)
    np.testing.assert_allclose(gust_ned(evs[1], 4.5), [0, 0, -1.0], atol=1e-12)
    w = wind_at(evs, 8.0)
    np.testing.assert_allclose(w.mean_ned_m_s, [1, 0, 0])
    assert w.turbulence_m_s == 0.0
    assert payload_at(evs, 4.0)[0] == 0.0
    m, j = payload_at(evs, 6.0)
    assert m == 0.2
    np.testing.assert_allclose(j, [0.001, 0.001, 0.002])
    assert payload_at(evs, 9.0)[0] == 0.0


def test_schema_description():
    rows = describe_scenario_schema()
    keys = [r[0] for r in rows]
    assert "duration_s" in keys and "controller_rates.inner_hz" in keys
    assert "vehicle.mass_kg" in keys and "reference.kind" in keys
    assert "events[type=rotor].efficiency" in keys
    assert "reference[kind=figure8].amplitude_m" in keys
    row = dict((r[0], r) for r in rows)["events[type=rotor].efficiency"]
    assert row[2] == "[0, 1]"
    assert set(REFERENCE_KINDS) == {"hover", "step", "waypoints", "figure8", "circle"}
    assert set(EVENT_TYPES) == {"rotor", "motor_off", "motor_on", "wind", "gust", "payload"}


class _Target:
    """The parts of a plant the timeline player drives."""

    def __init__(self):
        self.efficiency = np.ones(4)
        self.wind = None

    def set_efficiency(self, i, v):
        self.efficiency[i] = v

    def set_wind(self, mean, turbulence_m_s, tau_s):
        self.wind = np.asarray(mean, dtype=float)


def test_timeline_player_applies_an_event_due_a_hair_before_its_time(vehicle):
    """A clock 1e-12 s short of an event (t - origin in floating point) makes the event due; it must
    then act at its own time, not be applied as 'not yet happened' and lost (no re-evaluation)."""
    from sitl.timeline import TimelinePlayer

    wind = WindEvent(t_s=10.0, speed_m_s=3.0, from_deg=270.0)
    events = [RotorEvent(t_s=25.0, motor=3, efficiency=0.8), wind]
    player, target = TimelinePlayer(events, vehicle), _Target()
    for t in (9.999999999999, 24.999999999998, 30.0):
        player.apply(target, t)
    assert target.efficiency[2] == pytest.approx(0.8)
    np.testing.assert_allclose(target.wind, wind_mean_ned(wind), atol=1e-12)
    assert len(player.applied) == 2
