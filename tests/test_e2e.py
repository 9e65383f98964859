"""End to end over real UDP MAVLink: the SITL (lockstep) and ``pmrac-mav run`` as separate
processes; faults and wind injected live with ``pmrac-mav inject``; the companion SIGKILLed in
flight (the SITL's offboard-loss failsafe); the lockstep MAVLink flight against the in-process
simulator; ``pmrac-mav fly`` and the MAVLink benchmark; plus ``inject`` and ``profile play``
against an in-process SITL, and the struct-level MAVLink codec against pymavlink.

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
from pmrac_mav.link.transport import free_udp_port
from sitl.mavlink_vehicle import SitlThread, build_sitl

from conftest import ROOT, hover_scenario_toml, stop_process
WAIT_S = 240.0
HOVER_NED = np.array([0.0, 0.0, -2.0])


def _adaptive_controller_available() -> bool:
    try:
        from pmrac_mav.controller import Controller

        ctrl = Controller(load_vehicle(ROOT / "configs/vehicles/px4_sih_quadx.toml"), architecture="hierarchical")
        return ctrl.adaptive and hasattr(ctrl.estimates(), "lambda_hat")
    except Exception:  # noqa: BLE001 - any failure means: no adaptive controller to test
        return False


def read_rows(path: Path, truth: bool = False) -> list[dict]:
    """Complete rows of a CSV that another process is still writing (``#`` lines skipped); ``truth``:
    a SITL truth log, with the shared column names (``pos_n``, ``lambda_true_3``, ``motor_cmd_1``)."""
    from pmrac_mav.runtime.fly import truth_row

    if not path.is_file():
        return []
    text = path.read_text()
    lines = [ln for ln in text.split("\n")[:-1] if ln and not ln.startswith("#")]  # last may be partial
    if len(lines) < 2:
        return []
    rows = list(csv.DictReader(lines))
    return [truth_row(r) for r in rows] if truth else rows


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
        stop_process(self.p)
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
            rows = read_rows(truth, truth=True)
            t_fault = next((float(r["t_s"]) for r in rows if float(r["lambda_true_3"]) < 0.81), None)
            t_wind = next((float(r["t_s"]) for r in rows if float(r["wind_e"]) > 1.9), None)
            return (t_fault, t_wind) if t_fault is not None and t_wind is not None else None

        t_fault, t_wind = wait_for(injected, "fault and wind applied by the SITL", procs)
        t_last = max(t_fault, t_wind)
        wait_for(lambda: (rows := read_rows(comp_log)) and float(rows[-1]["t_s"]) > t_last + 15.0,
                 "15 s of flight after the injection", procs)

        comp.signal(signal.SIGTERM)  # clean shutdown: land, stop streaming, flush logs
        assert comp.wait(WAIT_S) == 0, comp.text()[-3000:]
        text = comp.text()
        assert "stopping: signal SIGTERM" in text
        wait_for(lambda: any(r["mode"] == "AUTO_LAND" for r in read_rows(truth, truth=True)[-50:]),
                 "the SITL landing after the companion left", (sitl,))
    finally:
        for p in (comp, sitl):
            if p is not None:
                p.stop()

    rows = read_rows(truth, truth=True)
    t = np.array([float(r["t_s"]) for r in rows])
    pos = np.array([[float(r[k]) for k in ("pos_n", "pos_e", "pos_d")] for r in rows])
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
    scenario.write_text(hover_scenario_toml(vehicle, 5.0, tail="""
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
"""))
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


# --------------------------------------------------------------------------- offboard loss, process level
def _drain_heartbeats(conn, out: list) -> None:
    from pmrac_mav.link.transport import read_messages

    for m in read_messages(conn) or []:
        if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1:
            out.append((m.custom_mode, bool(m.base_mode & 128)))


def _runs(values) -> list:
    """Consecutive duplicates removed."""
    out = []
    for v in values:
        if not out or out[-1] != v:
            out.append(v)
    return out


@pytest.mark.slow
def test_sigkilled_companion_the_sitl_holds_then_lands(tmp_path):
    """SIGKILL the companion in a lockstep hover (no clean shutdown): once lockstep gives up waiting the
    SITL runs on; its built-in controller takes the motors over after SIM_ACT_LOSS_T without setpoints
    (they are not left at the last command), the mode switches to HOLD after COM_OF_LOSS_T (reported in
    its heartbeats), then LAND after SIM_OBL_HOLD_T: touchdown, motors stopped, disarmed. All on
    simulated time."""
    from pmrac_mav.link.transport import PX4_MODE_HOLD, PX4_MODE_LAND, PX4_MODE_OFFBOARD, open_mavlink

    loss_t, hold_t = 1.0, 3.0
    p_api, p_gcs = free_udp_port(), free_udp_port()
    while p_gcs == p_api:
        p_gcs = free_udp_port()
    truth = tmp_path / "truth.csv"
    gcs = open_mavlink(f"udpin:127.0.0.1:{p_gcs}", source_system=255, source_component=190)
    heartbeats: list = []
    sitl = comp = None
    try:
        sitl = Proc("sitl", ["sitl", "--lockstep", "--lockstep-timeout", "1", "--connect", f"udpout:127.0.0.1:{p_api}",
                             "--connect", f"udpout:127.0.0.1:{p_gcs}", "--log", str(truth), "--seed", "3",
                             "--param", f"COM_OF_LOSS_T={loss_t}", "--param", f"SIM_OBL_HOLD_T={hold_t}",
                             "--param", "COM_DISARM_LAND=0.5"], tmp_path)
        comp = Proc("companion", ["run", "--connect", f"udpin:127.0.0.1:{p_api}", "--arm", "--offboard",
                                  "--lockstep", "--takeoff", "2", "--quiet"], tmp_path)

        def hovering():
            _drain_heartbeats(gcs, heartbeats)
            rows = read_rows(truth, truth=True)
            fly = [r for r in rows if r["mode"] == "OFFBOARD" and r["armed"] == "1"]
            if len(fly) < 2 or float(fly[-1]["scenario_t_s"]) < 4.0:
                return False
            pos = np.array([float(fly[-1][k]) for k in ("pos_n", "pos_e", "pos_d")])
            return np.linalg.norm(pos - HOVER_NED) < 0.3

        wait_for(hovering, "take-off and hover", (sitl, comp))
        comp.signal(signal.SIGKILL)
        assert comp.wait(WAIT_S) == -signal.SIGKILL

        def landed_and_disarmed():
            _drain_heartbeats(gcs, heartbeats)
            rows = read_rows(truth, truth=True)
            modes = [r["mode"] for r in rows]
            return "AUTO_LAND" in modes and rows[-1]["armed"] == "0" and rows
        rows = wait_for(landed_and_disarmed, "the SITL holding, landing and disarming", (sitl,))
        t_end = float(rows[-1]["t_s"])
        wait_for(lambda: (_drain_heartbeats(gcs, heartbeats) or heartbeats) and not heartbeats[-1][1]
                 and float(read_rows(truth, truth=True)[-1]["t_s"]) > t_end + 1.5, "a disarmed heartbeat", (sitl,))
    finally:
        for p in (comp, sitl):
            if p is not None:
                p.stop()
        gcs.close()

    rows = read_rows(truth, truth=True)
    t = np.array([float(r["t_s"]) for r in rows])
    modes = [r["mode"] for r in rows]
    cmd = np.array([[float(r[f"motor_cmd_{i}"]) for i in range(1, 5)] for r in rows])
    pos = np.array([[float(r[k]) for k in ("pos_n", "pos_e", "pos_d")] for r in rows])
    armed = np.array([r["armed"] == "1" for r in rows])
    assert _runs(modes)[-3:] == ["OFFBOARD", "AUTO_LOITER", "AUTO_LAND"]
    i_hold = modes.index("AUTO_LOITER", max(i for i, m in enumerate(modes) if m == "OFFBOARD"))
    i_land = modes.index("AUTO_LAND", i_hold)
    # setpoints stopped: the last command stays only SIM_ACT_LOSS_T (0.1 s), then the built-in controller
    # flies (changing commands); HOLD is reported COM_OF_LOSS_T after the last setpoint
    runs, j = [], 0  # runs of >= 3 identical logged commands before HOLD
    while j < i_hold:
        e = j
        while e + 1 < i_hold and np.array_equal(cmd[e + 1], cmd[j]):
            e += 1
        if e - j >= 2:
            runs.append((j, e))
        j = e + 1
    j0, j_end = runs[-1]  # the command the companion sent last, held
    assert np.all(cmd[j0] > 0.1) and modes[j0] == "OFFBOARD"  # a flying command, not idle motors
    assert t[j_end + 1] - t[j0] < 0.1 + 0.05, f"last command held {t[j_end + 1] - t[j0]:.3f} s"
    assert abs((t[i_hold] - t[j0]) - loss_t) < 0.05, f"HOLD {t[i_hold] - t[j0]:.3f} s after the last setpoint"
    assert np.all(np.abs(pos[j0:i_hold, 2] - pos[j0, 2]) < 0.3)  # stabilised where the loss happened
    # HOLD flies the hold controller where the loss happened
    hold = slice(i_hold, i_land)
    assert np.all(np.linalg.norm(pos[hold] - pos[i_hold], axis=1) < 0.5)
    assert abs((t[i_land] - t[i_hold]) - hold_t) < 0.05  # SIM_OBL_HOLD_T, simulated time
    # then LAND: touchdown, motors stopped, disarmed
    assert not armed[-1] and np.all(cmd[-1] == 0.0) and pos[-1, 2] > -0.05
    # the heartbeats told a ground station the same story
    hb_modes = _runs([m for m, _ in heartbeats])
    assert PX4_MODE_OFFBOARD in hb_modes and PX4_MODE_HOLD in hb_modes and PX4_MODE_LAND in hb_modes
    i_off = len(hb_modes) - 1 - hb_modes[::-1].index(PX4_MODE_OFFBOARD)
    assert hb_modes[i_off + 1:i_off + 3] == [PX4_MODE_HOLD, PX4_MODE_LAND]
    assert heartbeats[-1][1] is False


# --------------------------------------------------------------------------- lockstep MAVLink vs in-process
def _comparison_scenario(tmp_path, noise: bool) -> Path:
    vehicle = (ROOT / "configs/vehicles/px4_sih_quadx.toml").as_posix()
    path = tmp_path / ("noisy.toml" if noise else "exact.toml")
    path.write_text(hover_scenario_toml(vehicle, 10.0, head='name = "mavlink_vs_inprocess"\nseed = 7', takeoff_s=3.0,
                                        tail=f"""
[sensors]
enabled = {"true" if noise else "false"}
[[events]]
t_s = 5.0
type = "rotor"
motor = 3
efficiency = 0.7
"""))
    return path


def _both_ways(path: Path, log_dir: Path):
    from pmrac_mav.config.scenario import load_scenario
    from pmrac_mav.model.trajectory import Trajectory
    from pmrac_mav.runtime.fly import fly, read_truth, truth_on_scenario_time
    from pmrac_mav.sim.runner import simulate

    sc = load_scenario(path)
    inproc = simulate(sc, "hierarchical")
    # a long lockstep timeout: a stalled CI machine must not let the SITL run on without the controller
    res = fly(path, log_dir=log_dir, sitl_args=("--lockstep-timeout", "60"))
    assert res.sitl_stats["lockstep_timeouts"] == 0
    t, pos_mav = truth_on_scenario_time(read_truth(res.truth_log), sc.duration_s)
    log = inproc.log
    pos_in = np.column_stack([np.interp(t, log.t, log.col(c)) for c in ("pos_n", "pos_e", "pos_d")])
    ref = Trajectory.from_scenario(sc).sample(t)[:, 0:3]
    lam_mav = np.array(res.summary["lambda_hat_final"])
    lam_in = np.array(inproc.metrics["lambda_hat_final"])
    return t, pos_mav, pos_in, ref, lam_mav, lam_in


@pytest.mark.slow
@pytest.mark.skipif(not _adaptive_controller_available(), reason="needs the adaptive (hierarchical) controller")
def test_lockstep_over_mavlink_flies_the_in_process_trajectory(tmp_path):
    """The same scenario and seed, in lockstep over UDP MAVLink (two processes) and in-process
    (``simulate``), give the same trajectory: take-off, hover, rotor 3 to 0.7, λ̂ converging.

    Both clocks start at the same instant: the SITL's scenario timeline and the companion's reference
    start at the first position sample after arming (the handshake before it is not compared; the
    vehicle rests on the ground meanwhile), and a control tick runs in the same order (landed flag,
    outer loop, inner loop, physics). What may differ: MAVLink carries float32 (telemetry and motor
    commands), message times are whole milliseconds, and the truth log has 10 µm resolution.

    Exact agreement needs sensor noise off: with noise the SITL has drawn noise samples during the
    handshake, so the two runs see different (equally distributed) noise; then the error statistics
    must agree, not the samples.
    """
    t, pos_mav, pos_in, ref, lam_mav, lam_in = _both_ways(_comparison_scenario(tmp_path, noise=False),
                                                         tmp_path / "exact")
    assert t.size > 400 and t[0] < 0.05 and t[-1] > 9.9
    diff = np.linalg.norm(pos_mav - pos_in, axis=1)
    assert np.linalg.norm(pos_mav[-1] - ref[-1]) < 0.05 and np.ptp(pos_mav[:, 2]) > 1.9  # it flew
    assert diff.max() < 2e-4, f"max position difference {diff.max():.2e} m at t = {t[diff.argmax()]:.2f} s"
    assert np.all(np.abs(lam_mav - lam_in) < 1e-4), (lam_mav, lam_in)
    assert abs(lam_mav[2] - 0.7) < 0.05

    # sensor noise on: not the same samples, the same flight
    t, pos_mav, pos_in, ref, lam_mav, lam_in = _both_ways(_comparison_scenario(tmp_path, noise=True),
                                                         tmp_path / "noisy")
    rms_mav = np.sqrt(np.mean(np.sum((pos_mav - ref) ** 2, axis=1)))
    rms_in = np.sqrt(np.mean(np.sum((pos_in - ref) ** 2, axis=1)))
    assert 1 / 1.5 < rms_mav / rms_in < 1.5, (rms_mav, rms_in)
    assert np.max(np.linalg.norm(pos_mav - pos_in, axis=1)) < 0.05
    assert np.all(np.abs(lam_mav - lam_in) < 0.03), (lam_mav, lam_in)


# --------------------------------------------------------------------------- benchmark, fly
@pytest.mark.slow
def test_mavlink_benchmark_reports_finite_positive_figures():
    from pmrac_mav.runtime.benchmark import KEYS, run_mavlink_benchmark

    r = run_mavlink_benchmark(str(ROOT / "configs/scenarios/thesis_rotor3_wind.toml"), duration_s=2.0)
    for k in KEYS:
        assert k in r and np.isfinite(r[k]) and r[k] > 0, (k, r.get(k))
    assert r["simulated_s"] >= 2.0 and r["lockstep_timeouts"] == 0
    assert abs(r["inner_hz"] - 500.0) < 25.0  # the scenario's controller rate, answered sample by sample
    assert r["latency_p50_us"] <= r["latency_p99_us"] and r["latency_sitl_p50_us"] <= r["latency_sitl_p99_us"]


@pytest.mark.slow
def test_fly_command_flies_a_scenario_and_prints_a_summary(tmp_path):
    import json

    cli = [sys.executable, "-m", "pmrac_mav.cli", "fly"]
    r = subprocess.run(cli + [str(ROOT / "configs/scenarios/takeoff_hover.toml"), "--duration", "3", "--json",
                              "--log-dir", str(tmp_path)], cwd=ROOT, capture_output=True, text=True, timeout=WAIT_S)
    assert r.returncode == 0, r.stderr[-3000:]
    s = json.loads(r.stdout)
    assert s["scenario"] == "takeoff_hover" and s["clock"] == "lockstep" and not s["crashed"]
    assert 2.9 < s["duration_s"] <= 3.0 + 1e-6
    assert 0.0 < s["pos_err_rms_m"] <= s["pos_err_peak_m"] < 0.5
    assert len(s["lambda_hat_final"]) == 4 and s["realtime_factor"] > 0 and s["latency_p50_us"] > 0
    truth = read_rows(tmp_path / "truth.csv")
    assert truth and any(r["mode"] == "OFFBOARD" for r in truth)
    assert (tmp_path / "companion.csv").stat().st_size > 1000
    # the readable form, and bad input: one line, status 2, nothing started
    r = subprocess.run(cli + [str(tmp_path / "missing.toml")], cwd=ROOT, capture_output=True, text=True,
                       timeout=WAIT_S)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "missing.toml" in r.stderr


def test_fast_codec_frames_and_decodes_like_pymavlink():
    """The SITL's and the companion's struct-level MAVLink 2 codec: the same bytes as pymavlink
    (payload truncation, sequence numbers) and the same decoded messages; anything else (char fields,
    a bad CRC, two frames in one datagram) is left to pymavlink."""
    import math

    from pmrac_mav.link.transport import FAST_SETPOINT_IDS, FAST_TELEMETRY_IDS, FastCodec, mavlink as M

    ref_mav, fast_mav = M.MAVLink(None, srcSystem=1, srcComponent=191), M.MAVLink(None, srcSystem=1, srcComponent=191)
    codec = FastCodec(fast_mav, FAST_TELEMETRY_IDS + FAST_SETPOINT_IDS)
    msgs = [M.MAVLink_attitude_quaternion_message(1234, 0.99, 0.1, -0.2, 0.3, 0.01, 0.0, -1e-3, [0, 0, 0, 0]),
            M.MAVLink_local_position_ned_message(20, 0.0, 0.0, -2.0, 0.0, 0.0, 0.0),
            M.MAVLink_set_actuator_control_target_message(2000, 0, 1, 1, [0.1, 0.2, math.nan, 0.4, 0, 0, 0, 0]),
            M.MAVLink_highres_imu_message(5, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 0b111, 0),
            M.MAVLink_actuator_output_status_message(7, 15, [0.5] * 4 + [0.0] * 28),
            M.MAVLink_heartbeat_message(2, 12, 129, 6 << 16, 4, 3),
            M.MAVLink_extended_sys_state_message(0, 1),
            M.MAVLink_named_value_float_message(3, b"lam_hat_1", 0.9),
            M.MAVLink_attitude_quaternion_message(0, 0, 0, 0, 0, 0, 0, 0, [0, 0, 0, 0])] * 30  # seq wraps
    for m in msgs:
        raw = m.pack(ref_mav)
        ref_mav.seq = (ref_mav.seq + 1) & 0xFF
        assert codec.pack(m) == raw
        ref = M.MAVLink(None).parse_buffer(bytearray(raw))[0]
        got = codec.decode(raw)
        if m.get_type() == "NAMED_VALUE_FLOAT":
            assert got is None
            continue
        assert got.get_type() == ref.get_type() and got.get_seq() == ref.get_seq()
        assert (got.get_srcSystem(), got.get_srcComponent()) == (1, 191)
        assert str(got.to_dict()) == str(ref.to_dict()) and bytes(got.get_msgbuf()) == raw
    raw = bytearray(msgs[0].pack(ref_mav))
    raw[12] ^= 1
    assert codec.decode(bytes(raw)) is None
    assert codec.decode(msgs[0].pack(ref_mav) + msgs[1].pack(ref_mav)) is None


@pytest.mark.slow
def test_fly_signed_and_rates_output(tmp_path):
    """Both processes with one signing key (every frame signed and checked), then body rates + thrust."""
    import os

    from pmrac_mav.runtime.fly import fly

    key = tmp_path / "key"
    key.write_text("a passphrase both ends derive the same key from\n")
    os.chmod(key, 0o600)
    res = fly(ROOT / "configs/scenarios/takeoff_hover.toml", duration_s=3.0, log_dir=tmp_path / "signed",
              signing_key_file=key)
    sig = res.companion_stats["signing"]
    assert sig["accepted"] > 1000 and sig["unsigned_dropped"] == 0 and sig["bad_signature"] == 0
    assert res.summary["pos_err_peak_m"] < 0.5 and not res.summary["crashed"]
    res = fly(ROOT / "configs/scenarios/takeoff_hover.toml", duration_s=3.0, log_dir=tmp_path / "rates",
              output="rates-mavlink")
    s = res.summary
    assert s["output"] == "rates-mavlink" and s["layers"] == ["position (P-MRAC: disturbance estimate)", "attitude"]
    assert s["pos_err_peak_m"] < 0.5 and not s["crashed"] and not s["left_offboard"]
    assert res.companion_stats["counters"]["setpoints"] > 1000
