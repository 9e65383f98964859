"""Fly a scenario with the companion through real PX4 SITL on this project's plant.

``pmrac-mav fly SCENARIO --autopilot px4 --output actuators-dds|rates-mavlink``
(:func:`fly_px4_command`, engine :func:`fly_px4_companion`). Started, each as
its own process or thread and each ended again (processes by PID):

1. the plant as PX4's external simulator (:mod:`sitl.px4_hil`, a thread of
   this process) on ``127.0.0.1:4560+N``, paced at ``speed`` x real time
   (PX4 is in lockstep with it; the companion is not, so the pair runs on the
   wall clock), the scenario's timeline played on the simulated clock, the
   truth log, and the plant's injection port (``udpout:127.0.0.1:14570``:
   ``pmrac-mav inject --connect udpin:0.0.0.0:14570 ...``, ``profile play``,
   ``SIM_*`` parameters act on the plant during the flight);
2. with ``actuators-dds``: the Micro XRCE-DDS agent (``MICROXRCE_AGENT``) on a
   free loopback UDP port;
3. PX4 SITL instance ``N`` (``PX4_SITL_DIR``; N = 8 or 9, whichever ports are
   free) on the plant, booted isolated with the vehicle's airframe parameters
   (:func:`sitl.px4_hil.airframe.px4_env`), its uXRCE-DDS client pointed at
   that agent in DDS domain ``150 + pid % 30`` without a namespace;
4. once PX4 reports "Ready for takeoff": the companion, ``pmrac-mav run
   --output actuators-dds --dds-domain D`` or ``--output rates-mavlink
   --connect udpin:127.0.0.1:14540+N`` with ``--arm --offboard`` and the
   scenario; it takes off (scenarios that start in hover climb for the
   reference's ``takeoff_s``, and the plant delays the timeline by as much
   after PX4 arms), flies the scenario and asks PX4 to land.

The summary has the keys of ``pmrac-mav fly`` (metrics on scenario time from
the plant's *truth* against the scenario reference) plus what only this path
has: ``post_event_peak_debiased_m`` (the post-event peak with the mean error
of the hover before the first event removed: EKF2's frame sits a few cm off
the truth), ``lambda_hat_err_after_fault`` (largest ``|λ̂ - λ|`` of each faulted rotor
from 5 s after its event to the next event or the end, from the companion's
log), the lockstep real-time factor and PX4 answer latency, the DDS inner-loop
rate the companion achieved.

Sensors: the plant's HIL sensor noise with the GPS's slow Gauss-Markov drift
switched off (white GPS noise only, as PX4's EKF2 then tracks the truth to
about 0.1 m); noise-free sensors are refused (EKF2 does not pass PX4's
preflight checks on them: "heading estimate not stable"). With drift, the
vehicle follows the GPS's own error, and the truth-based figures measure the
GPS rather than the controller.

Over DDS PX4's ``vehicle_odometry`` (100 Hz, the ``dds_topics.yaml`` limit)
is the companion's attitude source, so its inner loop runs at about 100 Hz with
8/12 ms jittered sample spacing and about 10 ms more loop delay than in-process;
the companion flies its own gains (the scenario's controller file or the
built-in defaults) on this path: they hold there, where softer attitude gains
(:data:`SOFT_ATTITUDE_GAINS`, ``attitude_gains=``) limit-cycle in the tilted
wind hover (README, "The companion through real PX4 on the plant").
"""

from __future__ import annotations

import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from .fly import output_dir, process_figures, stop_child, tracking_summary

OUTPUTS_PX4 = ("actuators-dds", "rates-mavlink")
INSTANCES = (8, 9)
"""PX4 instance numbers this path uses (others are left to hand-started PX4s and ``px4sim --with-px4``)."""
DDS_DOMAIN_BASE = 150
READY_TIMEOUT_S = 150.0
"""Wall time for PX4 to boot on the plant and pass its preflight checks (cold numba cache included)."""
LAND_WAIT_S = 30.0
STOP_WAIT_S = 15.0
POLL_S = 0.1
FAULT_SETTLE_S = 5.0
SOFT_ATTITUDE_GAINS = {"k_att": "[4.0, 4.0, 2.0]", "kw": "[0.15, 0.15, 0.15]", "kiw": "[0.10, 0.10, 0.08]"}
"""Softened attitude gains an earlier version flew over DDS (for comparisons: ``attitude_gains=``): with
them the attitude cascade limit-cycles at ~0.7 Hz in the 17-degree wind hover, in-process as on PX4."""
PX4_LOOP_DELAY_S = {"actuators-dds": 0.0075, "rates-mavlink": 0.0}
"""Loop delay (``--loop-delay``) the companion's predictors use through real PX4 on the plant, per output.
``actuators-dds``: calibrated (README "Loop delay"): thesis_rotor3_wind, hierarchical, EKF2 on vision;
max |λ̂₃ − 0.8| from 5 s after the fault / post-event peak: at 0 0.025–0.033 / 0.095–0.099 m
(3 flights), 5 ms 0.022–0.034 / 0.100–0.101 m (6), 7.5 ms 0.020–0.023 / 0.100–0.102 m (4),
10 ms 0.018–0.024 / 0.100–0.114 m (7), 15 ms 0.019–0.020 (2), 20 ms 0.025, 25 ms 0.035; baseline
peak 0.320–0.321 m.  ``rates-mavlink``: PX4 closes the rate loop and the companion runs no attitude
predictor; not measured, 0."""
DDS_INNER_HZ = 100.0
RATES_INNER_HZ = 200.0


class Px4FlyError(RuntimeError):
    """A process failed or the flight did not complete (one line, exit 1)."""


class _Proc:
    """A child process, output to a file, ended by its PID (SIGINT/SIGTERM, then SIGKILL)."""

    def __init__(self, name: str, cmd: list[str], out: Path, *, env=None, cwd=None):
        self.name = name
        self.out = out
        self._fh = out.open("wb")
        try:
            self.p = subprocess.Popen(cmd, stdout=self._fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                      env=env, cwd=cwd, start_new_session=True)
        except OSError as exc:
            self._fh.close()
            raise Px4FlyError(f"cannot start {name} ({cmd[0]}): {exc.strerror or exc}") from None

    @property
    def pid(self) -> int:
        return self.p.pid

    def running(self) -> bool:
        return self.p.poll() is None

    def stop(self, sig=signal.SIGTERM, wait_s: float = STOP_WAIT_S) -> int | None:
        stop_child(self.p, sig, wait_s)
        if not self._fh.closed:
            self._fh.close()
        return self.p.poll()

    def last_line(self) -> str:
        try:
            lines = [ln for ln in self.out.read_text(errors="replace").splitlines() if ln.strip()]
        except OSError:
            lines = []
        return lines[-1].strip() if lines else f"{self.name} exited"


def _pick_instance(say) -> int:
    from sitl.px4_hil.px4 import free_instance
    from sitl.px4_hil.simulator import HilError

    try:
        return free_instance(INSTANCES[0], INSTANCES[-1])
    except HilError as exc:
        raise Px4FlyError(str(exc)) from None


def gains_config(base_path: Path | None, out: Path, gains: dict) -> Path:
    """A controller config file: ``base_path`` (default: the built-in defaults file) with the attitude
    gains ``gains`` (``{"k_att": "[..]", ...}``, e.g. :data:`SOFT_ATTITUDE_GAINS`) put in: a gain line
    already in the file is replaced, else it goes into ``[attitude]`` (overriding the derived gain)."""
    from ..resources import find_controller

    base = Path(base_path) if base_path is not None else find_controller("default")
    text = base.read_text()
    for key, value in gains.items():
        text, n = re.subn(rf"(?m)^{key}\s*=\s*\[[^\]]*\]", f"{key} = {value}", text, count=1)
        if n == 0:
            text, n = re.subn(r"(?m)^\[attitude\][^\n]*$", lambda m: f"{m.group(0)}\n{key} = {value}", text, count=1)
        if n != 1:
            raise ValueError(f"controller config {base}: no [attitude] table to set '{key}' in")
    out.write_text(text)
    return out


def fly_px4_companion(scenario_path, *, output: str, controller: str = "hierarchical",
                      duration_s: float | None = None, seed: int | None = None, log_dir=None,
                      perfect_sensors: bool = False, speed: float = 1.0, px4_dir=None, agent_path=None,
                      inject_url: str | None = None, wall_timeout_s: float | None = None,
                      ready_timeout_s: float = READY_TIMEOUT_S, run_args: tuple = (), estimator: str = "gps",
                      attitude_gains: dict | None = None, loop_delay_s: float | None = None, say=None) -> dict:
    """Fly ``scenario_path`` with the companion through real PX4 on the plant; the summary dict.

    Raises ``ValueError`` / ``ConfigError`` on bad input, :class:`Px4FlyError`
    (or ``sitl.px4_hil.simulator.HilError``) for a failed start or flight;
    every process started is ended before it returns or raises.
    """
    from ..config.scenario import load_scenario
    from ..link.transport import free_udp_port
    from ..resources import find_scenario
    from .fly import flight_span
    from sitl.dds_px4 import Px4NotAvailable, agent_binary
    from sitl.px4_hil.airframe import ESTIMATOR_SOURCES, VISION_EVERY, estimator_params, px4_env
    from sitl.px4_hil.defaults import DEFAULT_INJECT_URL
    from sitl.px4_hil.flight import simulator_thread
    from sitl.px4_hil.px4 import Px4Process, find_px4
    from sitl.px4_hil.sensors import HilNoise
    from sitl.px4_hil.simulator import HilOptions, from_scenario

    say = say or (lambda text: None)
    if output not in OUTPUTS_PX4:
        raise ValueError(f"--autopilot px4 flies the companion with --output {' or '.join(OUTPUTS_PX4)}, "
                         f"got {output!r}")
    if perfect_sensors:
        raise ValueError("--perfect-sensors: PX4's EKF2 does not pass its preflight checks on noise-free sensors "
                         "('heading estimate not stable'); not on --autopilot px4")
    if estimator not in ESTIMATOR_SOURCES:
        raise ValueError(f"--px4-estimator must be one of {', '.join(ESTIMATOR_SOURCES)}, got {estimator!r}")
    if loop_delay_s is None:
        loop_delay_s = PX4_LOOP_DELAY_S[output]
    if not (math.isfinite(loop_delay_s) and 0.0 <= loop_delay_s <= 0.1):
        raise ValueError(f"--loop-delay must be in [0, 0.1] s, got {loop_delay_s!r}")
    if not (math.isfinite(speed) and 0.05 <= speed <= 2.0):
        raise ValueError(f"speed must be in [0.05, 2] x real time, got {speed!r}")
    path = find_scenario(scenario_path)
    sc = load_scenario(path)
    scen_s, flight_s = flight_span(sc, duration_s)
    build = find_px4(px4_dir)                       # HilError: PX4 not found (one line)
    agent = None
    if output == "actuators-dds":
        try:
            agent = agent_binary(agent_path)
        except Px4NotAvailable as exc:
            raise Px4FlyError(f"actuators-dds needs the Micro XRCE-DDS agent: {exc}") from None
        try:
            import cyclonedds  # noqa: F401
        except ImportError:
            raise ValueError("actuators-dds needs the dds extra: pip install 'pmrac-mav[dds]'") from None
    tmp, out = output_dir(log_dir, "pmrac-fly-px4-")
    truth, comp_log, comp_stats = out / "truth.csv", out / "companion.csv", out / "companion_stats.json"
    for f in (truth, comp_log, comp_stats):
        if f.exists():
            f.unlink()
    instance = _pick_instance(say)
    domain = DDS_DOMAIN_BASE + os.getpid() % 30
    climb = 0.0 if sc.initial.on_ground else float(sc.reference.takeoff_s)
    noise = HilNoise(gps_h_drift_m=0.0, gps_v_drift_m=0.0)
    opt = HilOptions(port=4560 + instance, speed=speed, log_path=str(truth),
                     inject_url=inject_url if inject_url is not None else DEFAULT_INJECT_URL,
                     timeline_start="arm", timeline_delay_s=climb, connect_timeout_s=ready_timeout_s,
                     hold_last=output == "actuators-dds", vision_every=VISION_EVERY if estimator == "vision" else 0)
    sim = from_scenario(sc, seed=seed, noise=noise, options=opt, log=lambda text: say(f"plant: {text}"))
    sim.listen()                                    # HilError: port in use (nothing started yet)
    agent_port = free_udp_port()
    env = dict(os.environ)
    for k in list(env):
        if k.startswith("PX4_PARAM_") or k in ("PX4_SIMULATOR", "PX4_SIM_MODEL", "PX4_SYS_AUTOSTART"):
            del env[k]
    px4_vars = px4_env(sc.vehicle, estimator_params(estimator, noise))
    px4_vars.update({"PX4_UXRCE_DDS_PORT": str(agent_port), "PX4_UXRCE_DDS_NS": "", "ROS_DOMAIN_ID": str(domain),
                     "PX4_PARAM_UXRCE_DDS_PTCFG": "1"})
    px4 = Px4Process(build, instance=instance, env=px4_vars, log_path=str(out / "px4.log"),
                     workdir=str(out / "px4") if tmp is None else None)
    errors: list = []
    thread = simulator_thread(sim, errors)
    agent_proc = comp = None
    summary: dict = {}
    cst: dict = {}
    from .gc_pauses import GcPauses

    plant_gc = GcPauses().install()                 # the plant thread runs in this process
    try:
        thread.start()
        if agent is not None:
            agent_proc = _Proc("the DDS agent", [str(agent), "udp4", "-p", str(agent_port)], out / "agent.log")
            time.sleep(0.3)
            if not agent_proc.running():
                raise Px4FlyError(f"the Micro XRCE-DDS agent exited ({agent_proc.p.returncode}) on udp "
                                  f"127.0.0.1:{agent_port}: {agent_proc.last_line()}")
        px4.start()
        say(f"PX4 instance {instance} (pid {px4.proc.pid}) on the plant at 127.0.0.1:{opt.port}"
            + (f", DDS agent pid {agent_proc.pid} on udp {agent_port}, domain {domain}" if agent_proc else "")
            + f"; plant injection port {opt.inject_url}; logs in {out}")
        _wait_ready(px4, sim, errors, agent_proc, ready_timeout_s)
        say("PX4 ready for take-off; starting the companion")
        if output == "actuators-dds":
            link_args = ["--dds-domain", str(domain), "--inner-hz", f"{DDS_INNER_HZ:g}"]
        else:
            link_args = ["--connect", f"udpin:127.0.0.1:{px4.offboard_port}", "--inner-hz", f"{RATES_INNER_HZ:g}"]
        if attitude_gains:
            link_args += ["--config", str(gains_config(_scenario_controller_file(sc), out / "controller_gains.toml",
                                                       attitude_gains))]
        c_args = [sys.executable, "-m", "pmrac_mav.cli", "run", "--output", output, *link_args,
                  "--scenario", str(path), "--controller", controller, "--arm", "--offboard",
                  "--flight-duration", repr(flight_s), "--log", str(comp_log), "--stats", str(comp_stats),
                  "--on-exit", "land", "--connect-timeout", "60", "--loop-delay", repr(float(loop_delay_s)),
                  *run_args]
        comp = _Proc("the companion", c_args, out / "companion.out", env=dict(os.environ, PYTHONUNBUFFERED="1"))
        say(f"companion pid {comp.pid}: pmrac-mav run --output {output} ({controller})")
        wall = wall_timeout_s if wall_timeout_s is not None else 120.0 + 3.0 * (flight_s + 5.0) / speed
        deadline = time.monotonic() + wall
        next_say = time.monotonic() + 5.0
        while comp.running():
            _check(px4, sim, errors, agent_proc)
            if time.monotonic() > deadline:
                raise Px4FlyError(f"the flight did not finish within {wall:.0f} s of wall time")
            if time.monotonic() > next_say and sim.timeline_start_s is not None:
                next_say = time.monotonic() + 5.0
                say(f"scenario t = {sim.t_s - sim.timeline_origin_s:.1f} / {scen_s:g} s")
            time.sleep(POLL_S)
        rc = comp.stop()
        cst = json.loads(comp_stats.read_text()) if comp_stats.is_file() else {}
        time.sleep(0.5)
        _check(px4, sim, errors, agent_proc)     # a failing plant / PX4 is the cause, not the companion
        if rc != 0:
            raise Px4FlyError(f"the companion exited with status {rc}: {comp.last_line()}")
        # the companion asked PX4 to land: let it touch down and disarm
        # (PX4's log, not the plant's view: a disarmed PX4 fed by an offboard controller stops answering)
        end = time.monotonic() + LAND_WAIT_S
        while time.monotonic() < end and not errors and px4.alive() and not _disarmed(px4):
            time.sleep(POLL_S)
        summary["px4_disarmed_after_landing"] = _disarmed(px4)
    finally:
        if comp is not None:
            comp.stop(signal.SIGTERM)
        px4_rc = px4.stop()
        if agent_proc is not None:
            agent_proc.stop(signal.SIGINT)
        sim.stop()
        thread.join(30.0)
        sim.close()
        px4.cleanup()
        plant_gc.remove()
    if errors:
        raise errors[0]
    if not cst.get("flew"):
        raise Px4FlyError(f"the companion did not fly ({cst.get('reason', 'no statistics written')})")
    simsum = sim.summary()
    summary = {**summarise_px4(sc, truth, comp_log, scen_s, climb, cst, simsum, controller=controller), **summary}
    summary.update({"px4_build": str(build), "px4_instance": instance, "px4_exit_status": px4_rc,
                    "dds_domain": domain if output == "actuators-dds" else None,
                    "sensors": "HIL noise, GPS white noise (no drift)"
                               + (", external-vision position 50 Hz" if estimator == "vision" else ""),
                    "px4_estimator": estimator, "loop_delay_s": loop_delay_s,
                    "plant_gc": plant_gc.as_dict(), "companion_gc": cst.get("gc"),
                    "log_dir": None if tmp is not None else str(out)})
    if tmp is not None:
        tmp.cleanup()
    return summary


def _scenario_controller_file(sc) -> Path | None:
    p = getattr(sc, "controller_path", None)
    return Path(p) if p is not None else None


def _check(px4, sim, errors, agent_proc) -> None:
    if errors:
        raise errors[0]
    if not px4.alive():
        raise Px4FlyError(f"PX4 exited (status {px4.proc.returncode}); its log ends: "
                          + px4.log_tail(3).replace("\n", " | "))
    if agent_proc is not None and not agent_proc.running():
        raise Px4FlyError(f"the DDS agent exited ({agent_proc.p.returncode}): {agent_proc.last_line()}")


def _disarmed(px4) -> bool:
    text = px4.log_text()
    i = text.rfind("Armed by external command")
    return i >= 0 and "Disarmed" in text[i:]


def _wait_ready(px4, sim, errors, agent_proc, timeout_s: float) -> None:
    end = time.monotonic() + timeout_s
    while "Ready for takeoff" not in px4.log_text():
        _check(px4, sim, errors, agent_proc)
        if time.monotonic() > end:
            state = ("PX4 did not connect to the plant" if sim.wall_connect is None else
                     "PX4 connected but never answered the plant" if not sim.engaged else
                     "PX4 runs on the plant but its preflight checks did not pass")
            why = [ln.strip() for ln in px4.log_text().splitlines() if "Preflight Fail" in ln or "ERROR" in ln]
            raise Px4FlyError(f"PX4 not ready for take-off within {timeout_s:g} s ({state}); "
                              + (f"PX4 last said: {why[-1]}" if why else
                                 "its log ends: " + px4.log_tail(3).replace("\n", " | ")))
        time.sleep(POLL_S)


# --------------------------------------------------------------------------- summary
def _companion_series(comp_log: Path, t0_s: float | None, climb_s: float) -> dict:
    """Companion log columns with ``scen_t`` = scenario time (its ``t_s`` is the autopilot's clock)."""
    import csv

    if t0_s is None or not comp_log.is_file():
        return {}
    with comp_log.open(newline="") as fh:
        rows = list(csv.DictReader(ln for ln in fh if not ln.startswith("#")))
    if not rows:
        return {}
    cols = {}
    for k in ("t_s", "offboard", "flying", *(f"lambda_hat_{i}" for i in range(1, 5))):
        if k in rows[0]:
            cols[k] = np.array([float(r[k]) if r[k] not in ("", None) else math.nan for r in rows])
    cols["scen_t"] = cols["t_s"] - float(t0_s) - climb_s
    return cols


def lambda_errors_after_faults(events, series: dict, scen_s: float, settle_s: float = FAULT_SETTLE_S) -> list:
    """For each rotor-efficiency event: the largest ``|λ̂_m - efficiency|`` from ``settle_s`` after it to
    the next rotor event of that motor (or the end)."""
    out = []
    rotor_ev = [e for e in events if e.type == "rotor"]
    for ev in rotor_ev:
        m = int(ev.motor)
        col = series.get(f"lambda_hat_{m}")
        if col is None:
            continue
        later = [e.t_s for e in rotor_ev if int(e.motor) == m and e.t_s > ev.t_s]
        t_end = min(later + [scen_s])
        t = series["scen_t"]
        sel = (t >= ev.t_s + settle_s) & (t <= t_end) & np.isfinite(col)
        if sel.any():
            err = np.abs(col[sel] - float(ev.efficiency))
            out.append({"t_s": ev.t_s, "motor": m, "efficiency": float(ev.efficiency),
                        "from_s": ev.t_s + settle_s, "to_s": float(t[sel][-1]),
                        "max_abs_err": round(float(err.max()), 4),
                        "final": round(float(col[sel][-1]), 4)})
    return out


def summarise_px4(sc, truth_path: Path, comp_log: Path, scen_s: float, climb_s: float, cst: dict, simsum: dict,
                  *, controller: str) -> dict:
    """The ``fly`` summary keys for this path (truth vs the scenario reference on scenario time)."""
    from .fly import read_truth, scenario_reference, truth_on_scenario_time

    truth = read_truth(truth_path) if Path(truth_path).is_file() else {}
    t, pos = truth_on_scenario_time(truth, scen_s)
    out: dict = {"scenario": sc.name, "controller": controller, "autopilot": "px4",
                 "clock": "real time (PX4 lockstep on the plant, paced)",
                 "output": cst.get("output"), "layers": cst.get("layers"),
                 "duration_s": float(t[-1]) if t.size else 0.0}
    if t.size:
        out.update(tracking_summary(sc, truth, t, pos, scen_s))
        err = pos - scenario_reference(sc).sample(t)[:, 0:3]
        first = min((e.t_s for e in sc.events), default=None)
        # EKF2's local frame sits a few cm off the truth (its origin is a noisy GPS fix, its height the
        # barometer's): the same peak with the mean error of the hover before the first event removed
        pre = t < first if first is not None else np.zeros(t.shape, bool)
        if pre.sum() > 10 and np.any(~pre):
            bias = err[pre].mean(axis=0)
            out["pre_event_bias_ned_m"] = [round(float(v), 4) for v in bias]
            out["post_event_peak_debiased_m"] = float(np.linalg.norm(err[~pre] - bias, axis=1).max())
    out["crashed"] = bool(simsum.get("crashed"))
    out["crash_reason"] = simsum.get("crash_reason")
    series = _companion_series(comp_log, cst.get("t0_s"), climb_s)
    if series and "offboard" in series:
        w = (series["scen_t"] >= 0.0) & (series["scen_t"] <= scen_s)
        out["left_offboard"] = bool(np.any(series["offboard"][w] < 0.5)) if w.any() else None
    est = cst.get("estimates_final") or {}
    adaptive = controller != "baseline"
    estimated = adaptive and cst.get("output") != "rates-mavlink"   # rates: PX4 allocates
    out["lambda_hat_final"] = est.get("lambda_hat") if estimated else None
    out["lambda_hat_err_after_fault"] = (lambda_errors_after_faults(sc.events, series, scen_s)
                                         if estimated and series else None)
    out["theta_d_pos_hat_final_n"] = est.get("theta_d_pos_n") if adaptive else None
    out.update(process_figures(cst, {}))                 # no SITL process: its figures are None
    fw = cst.get("flight_wall_s") or cst.get("wall_span_s")
    out["inner_loop_hz"] = round(out["setpoints"] / fw, 1) if fw else None
    out["plant_lockstep_realtime_factor"] = simsum.get("lockstep_realtime_factor")
    out["px4_answer_latency_ms_p50"] = simsum.get("answer_latency_ms_p50")
    out["px4_answer_latency_ms_p99"] = simsum.get("answer_latency_ms_p99")
    out["plant_late_samples"] = simsum.get("late_samples")
    out["plant_pace_late_max_ms"] = simsum.get("pace_late_max_ms")
    out["plant_pace_slipped_ms"] = simsum.get("pace_slipped_ms")
    out["plant_held_samples"] = simsum.get("held_samples")
    out["plant_injections"] = simsum.get("injections")
    out["events_applied"] = simsum.get("events_applied")
    return out


# --------------------------------------------------------------------------- CLI
def fly_px4_command(args) -> int:
    """``pmrac-mav fly SCENARIO --autopilot px4 --output MODE``: print the summary; exit status."""
    from ..config.schema import ConfigError
    from .fly import format_summary
    from sitl.px4_hil.simulator import HilError

    prog = "pmrac-mav fly"
    try:
        if getattr(args, "signing_key", None):
            raise ValueError("--signing-key: real PX4 SITL here runs unsigned MAVLink; not on --autopilot px4")
        if getattr(args, "gcs", None):
            raise ValueError("--gcs: connect a ground station to PX4's own port (udp 14550 / 18570+N) instead")
        quiet = bool(getattr(args, "quiet", False) or getattr(args, "json", False))
        say = (lambda text: None) if quiet else (lambda text: print(f"fly: {text}", file=sys.stderr, flush=True))
        from .gc_pauses import freeze_heap

        freeze_heap()           # this process hosts the plant's real-time thread (a process-wide choice)
        res = fly_px4_companion(args.scenario, output=args.output, controller=args.controller,
                                duration_s=args.duration, seed=args.seed, log_dir=args.log_dir,
                                perfect_sensors=bool(getattr(args, "perfect_sensors", False)),
                                estimator=getattr(args, "px4_estimator", None) or "gps",
                                loop_delay_s=getattr(args, "loop_delay", None), say=say)
    except (ValueError, ConfigError) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr, flush=True)
        return 2
    except (Px4FlyError, HilError, OSError) as exc:
        text = str(exc) if not isinstance(exc, OSError) else (exc.strerror or str(exc))
        print(f"{prog}: error: {text}", file=sys.stderr, flush=True)
        return 1
    if args.json:
        print(json.dumps(res), flush=True)
    else:
        extra = []
        for e in res.get("lambda_hat_err_after_fault") or []:
            extra.append(f"λ̂_{e['motor']} vs {e['efficiency']:g} from t={e['from_s']:g} s: max |err| "
                         f"{e['max_abs_err']:.3f}, final {e['final']:.3f}")
        lines = [format_summary(res)] + [f"{'after fault':<36}  {x}" for x in extra]
        if res.get("post_event_peak_debiased_m") is not None:
            lines.append(f"{'peak after first event, debiased':<36}  {res['post_event_peak_debiased_m']:.3f} m "
                         f"(hover bias before it {res['pre_event_bias_ned_m']} m NED)")
        lines.append(f"{'real PX4':<36}  instance {res['px4_instance']}, plant lockstep "
                     f"{res.get('plant_lockstep_realtime_factor')}x, inner loop {res.get('inner_loop_hz')} Hz, "
                     f"crashed {res.get('crashed')}, disarmed after landing {res.get('px4_disarmed_after_landing')}")
        print("\n".join(lines), flush=True)
    return 0
