"""End to end over real UDP MAVLink: the SITL (lockstep) and ``pmrac-mav run`` as separate
processes; faults and wind injected live with ``pmrac-mav inject``; plus ``inject`` and
``profile play`` against an in-process SITL.

Every wait is a generous wall-clock upper bound (slow CI); the assertions are on
simulated time and logged values only. Every process started here is ended here, by PID.
"""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from pmrac_mav.config.vehicle import load_vehicle
from pmrac_mav.runtime.cli import cmd_inject, cmd_profile_play
from pmrac_mav.runtime.transport import free_udp_port
from sitl.mavlink_vehicle import SitlThread, build_sitl

ROOT = Path(__file__).resolve().parents[1]
WAIT_S = 240.0
HOVER_NED = np.array([0.0, 0.0, -2.0])


def _adaptive_controller_available() -> bool:
    try:
        from pmrac_mav.controller import Controller

        ctrl = Controller(load_vehicle(ROOT / "configs/vehicles/px4_sih_quadx.toml"), architecture="hierarchical")
        return ctrl.adaptive and hasattr(ctrl.estimates(), "lambda_hat")
    except Exception:  # noqa: BLE001 - any failure means: no adaptive controller to test
        return False


def read_rows(path: Path) -> list[dict]:
    """Complete rows of a CSV that another process is still writing (``#`` lines skipped)."""
    if not path.is_file():
        return []
    text = path.read_text()
    lines = [ln for ln in text.split("\n")[:-1] if ln and not ln.startswith("#")]  # last may be partial
    if len(lines) < 2:
        return []
    return list(csv.DictReader(lines))


class Proc:
    """A child process with its output in a file; ended by PID in ``stop``."""

    def __init__(self, name: str, args: list[str], tmp: Path):
        self.name = name
        self.out = tmp / f"{name}.out"
        self._fh = self.out.open("w")
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.p = subprocess.Popen([sys.executable, "-m", "pmrac_mav.cli", *args], stdout=self._fh,
                                  stderr=subprocess.STDOUT, cwd=ROOT, env=env)

    def signal(self, sig) -> None:
        if self.p.poll() is None:
            os.kill(self.p.pid, sig)

    def wait(self, timeout: float) -> int:
        return self.p.wait(timeout)

    def stop(self) -> None:
        if self.p.poll() is None:
            os.kill(self.p.pid, signal.SIGTERM)
            try:
                self.p.wait(30)
            except subprocess.TimeoutExpired:
                os.kill(self.p.pid, signal.SIGKILL)
                self.p.wait(30)
        self._fh.close()

    def text(self) -> str:
        return self.out.read_text() if self.out.is_file() else ""


def wait_for(pred, what: str, procs=(), timeout_s: float = WAIT_S):
    deadline = time.monotonic() + timeout_s
    while True:
        value = pred()
        if value:
            return value
        for p in procs:
            if p.p.poll() is not None:
                raise AssertionError(f"{p.name} exited ({p.p.returncode}) before {what}:\n{p.text()[-3000:]}")
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.1)


@pytest.mark.slow
@pytest.mark.skipif(not _adaptive_controller_available(), reason="needs the adaptive (hierarchical) controller")
def test_sitl_and_companion_processes_fly_and_adapt_to_live_faults(tmp_path):
    p_api = free_udp_port()
    p_gcs = free_udp_port()
    while p_gcs == p_api:
        p_gcs = free_udp_port()
    truth, comp_log, stats = tmp_path / "truth.csv", tmp_path / "companion.csv", tmp_path / "stats.json"
    sitl = Proc("sitl", ["sitl", "--lockstep", "--connect", f"udpout:127.0.0.1:{p_api}",
                         "--connect", f"udpout:127.0.0.1:{p_gcs}", "--log", str(truth), "--seed", "11"], tmp_path)
    comp = None
    try:
        comp = Proc("companion", ["run", "--connect", f"udpin:127.0.0.1:{p_api}", "--arm", "--offboard",
                                  "--lockstep", "--duration", "600", "--log", str(comp_log), "--stats", str(stats),
                                  "--tlog", str(tmp_path / "companion.tlog")], tmp_path)
        procs = (sitl, comp)

        def hovering():
            rows = read_rows(comp_log)
            if not rows or float(rows[-1]["t_s"]) < 8.0:
                return None
            pos = np.array([float(rows[-1][k]) for k in ("pos_n", "pos_e", "pos_d")])
            return rows if np.linalg.norm(pos - HOVER_NED) < 0.3 else None

        wait_for(hovering, "take-off and hover", procs)

        # live injection through the CLI, on the ground-station link
        for args in (["motor", "3", "--efficiency", "0.8"], ["wind", "--speed", "2", "--from", "270"]):
            r = subprocess.run([sys.executable, "-m", "pmrac_mav.cli", "inject", "--connect",
                                f"udpin:127.0.0.1:{p_gcs}", *args], cwd=ROOT, capture_output=True, text=True,
                               timeout=WAIT_S)
            assert r.returncode == 0, r.stderr

        def injected():
            rows = read_rows(truth)
            t_fault = next((float(r["t_s"]) for r in rows if float(r["lambda_3"]) < 0.81), None)
            t_wind = next((float(r["t_s"]) for r in rows if float(r["wind_e_m_s"]) > 1.9), None)
            return (t_fault, t_wind) if t_fault is not None and t_wind is not None else None

        t_fault, t_wind = wait_for(injected, "fault and wind applied by the SITL", procs)
        t_last = max(t_fault, t_wind)
        wait_for(lambda: (rows := read_rows(comp_log)) and float(rows[-1]["t_s"]) > t_last + 15.0,
                 "15 s of flight after the injection", procs)

        comp.signal(signal.SIGTERM)  # clean shutdown: land, stop streaming, flush logs
        assert comp.wait(WAIT_S) == 0, comp.text()[-3000:]
        text = comp.text()
        assert "stopping: signal SIGTERM" in text
        wait_for(lambda: any(r["mode"] == "AUTO_LAND" for r in read_rows(truth)[-50:]),
                 "the SITL landing after the companion left", (sitl,))
    finally:
        for p in (comp, sitl):
            if p is not None:
                p.stop()

    rows = read_rows(truth)
    t = np.array([float(r["t_s"]) for r in rows])
    pos = np.array([[float(r[k]) for k in ("pos_n_m", "pos_e_m", "pos_d_m")] for r in rows])
    flying = (t > t_fault - 2.0) & np.array([r["mode"] == "OFFBOARD" for r in rows])
    err = np.linalg.norm(pos[flying] - HOVER_NED, axis=1)
    assert flying.sum() > 100 and err.max() < 1.0, f"left the hover box: {err.max():.2f} m"

    from pmrac_mav.sim.log import FlightLog

    log = FlightLog.load(comp_log)
    lam3 = log.col("lambda_hat_3")
    before = lam3[(log.t > t_fault - 3.0) & (log.t < t_fault)]
    after = lam3[log.t > t_last + 10.0]
    assert abs(before.mean() - 1.0) < 0.05
    assert abs(after.mean() - 0.8) < 0.06, f"lambda_hat_3 after the fault: {after.mean():.3f}"
    others = np.column_stack([log.col(f"lambda_hat_{i}") for i in (1, 2, 4)])[log.t > t_last + 10.0]
    assert np.all(np.abs(others.mean(axis=0) - 1.0) < 0.08)
    import json

    st = json.loads(stats.read_text())
    assert st["flew"] and not st["safety_hold"] and st["realtime_factor"] > 0
    assert (tmp_path / "companion.tlog").stat().st_size > 10_000


# --------------------------------------------------------------------------- inject / profile, in-process SITL
class Args:
    def __init__(self, **kw):
        self.__dict__.update(kw)


@pytest.fixture
def sitl_gcs():
    port = free_udp_port()
    sitl = build_sitl(vehicle=load_vehicle(ROOT / "configs/vehicles/px4_sih_quadx.toml"))
    sitl.open([f"udpout:127.0.0.1:{port}"])
    with SitlThread(sitl):
        yield sitl, f"udpin:127.0.0.1:{port}"


def test_inject_cli_functions_change_the_sitl(sitl_gcs):
    sitl, url = sitl_gcs
    common = dict(connect=url, timeout=30.0, verbose=False)
    assert cmd_inject(Args(what="motor", motor=2, efficiency=0.7, off=False, on=False, backend="auto", **common)) == 0
    assert sitl.plant.efficiency[1] == pytest.approx(0.7)
    assert cmd_inject(Args(what="motor", motor=1, efficiency=0.9, off=False, on=False, backend="mavsdk",
                           **common)) == 0  # MAVSDK ParamAsync
    assert sitl.plant.efficiency[0] == pytest.approx(0.9)
    assert cmd_inject(Args(what="wind", speed=3.0, from_deg=270.0, turb=0.5, tc=None, backend="auto", **common)) == 0
    np.testing.assert_allclose(sitl.plant.wind.mean_ned_m_s, [0.0, 3.0, 0.0], atol=1e-6)
    assert sitl.params["SIM_WIND_TURB"] == pytest.approx(0.5)
    # off / on through MAVSDK's FailureAsync (auto) and through pymavlink
    assert cmd_inject(Args(what="motor", motor=4, efficiency=None, off=True, on=False, backend="auto", **common)) == 0
    assert sitl.plant.efficiency[3] == 0.0
    assert cmd_inject(Args(what="motor", motor=4, efficiency=None, off=False, on=True, backend="pymavlink",
                           **common)) == 0
    assert sitl.plant.efficiency[3] == 1.0
    sitl.params.set("SYS_FAILURE_EN", 0)
    assert cmd_inject(Args(what="motor", motor=1, efficiency=None, off=True, on=False, backend="pymavlink",
                           **common)) == 1  # refused: one line on stderr, status 1
    assert sitl.plant.efficiency[0] == pytest.approx(0.9)


def test_profile_play_sends_a_scenario_timeline(sitl_gcs, tmp_path):
    sitl, url = sitl_gcs
    vehicle = (ROOT / "configs/vehicles/px4_sih_quadx.toml").as_posix()
    scenario = tmp_path / "profile.toml"
    scenario.write_text(f"""
duration_s = 5.0
vehicle = "{vehicle}"
[initial]
position_ned_m = [0.0, 0.0, 0.0]
on_ground = true
[reference]
kind = "hover"
position_ned_m = [0.0, 0.0, -2.0]
[[events]]
t_s = 0.2
type = "rotor"
motor = 3
efficiency = 0.8
[[events]]
t_s = 0.4
type = "wind"
speed_m_s = 2.5
from_deg = 270.0
[[events]]
t_s = 0.6
type = "motor_off"
motor = 1
[[events]]
t_s = 0.9
type = "motor_on"
motor = 1
[[events]]
t_s = 1.0
type = "rotor"
motor = 2
efficiency = 0.6
ramp_s = 0.5
""")
    seen = []

    def watch():
        seen.append(sitl.plant.efficiency.copy())

    args = Args(file=str(scenario), connect=url, backend="pymavlink", start="now", delay=0.0, timeout=30.0,
                verbose=False, quiet=True)
    t0 = sitl.t_s
    assert cmd_profile_play(args) == 0
    assert sitl.t_s - t0 >= 1.5  # played on the vehicle clock, to the end of the last ramp
    np.testing.assert_allclose(sitl.plant.efficiency, [1.0, 0.6, 0.8, 1.0], atol=1e-6)
    np.testing.assert_allclose(sitl.plant.wind.mean_ned_m_s, [0.0, 2.5, 0.0], atol=1e-5)
    assert sitl.stats["failures_injected"] == 2  # motor 1 off, then on
    assert sitl.stats["param_set"] >= 4  # ramp of motor 2 sent as a series
