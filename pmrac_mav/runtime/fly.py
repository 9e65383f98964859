"""Fly a scenario over MAVLink from one call: the SITL and the companion as two processes.

:func:`fly` is ``pmrac-mav fly`` (and the MAVLink benchmark's engine): it
starts ``pmrac-mav sitl --scenario FILE`` (lockstep by default) and
``pmrac-mav run --scenario FILE --arm --offboard`` on one loopback UDP port,
lets the companion fly the scenario for its duration (scenario time, which is
the SITL's timeline and the companion's reference time: both start at the
first position sample after arming), stops both by PID and summarises the
flight from the logs both wrote:

- position error (peak, RMS, per axis, after the first event, settling after
  the last one) from the SITL's *truth* log against the scenario's reference,
  on scenario time;
- the adaptive estimates at the end, from the companion;
- real-time factor and the telemetry -> setpoint latency, inside the companion
  and as seen by the SITL; peak memory of both processes.

A scenario that starts in hover is flown from the ground (the SITL always
starts there): the companion climbs for the reference's ``takeoff_s`` first and
the SITL delays the timeline by as much, so scenario time 0 is the start of the
hover and the metrics cover ``[0, duration]`` of it, as in the in-process
simulator.
"""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

DEFAULT_CONTROLLER = "hierarchical"
STARTUP_WALL_S = 120.0
"""Wall-clock allowance for starting both processes and the handshake (slow CI, cold caches)."""
LOCKSTEP_WALL_PER_SIM_S = 5.0
"""Wall-clock allowance per simulated second in lockstep (a generous bound, not a target)."""
REALTIME_WALL_PER_SIM_S = 2.0
STOP_WAIT_S = 30.0
POLL_S = 0.05
PROGRESS_EVERY_S = 2.0


class FlyError(RuntimeError):
    """A process failed or a flight did not complete (one line, for the CLI)."""


@dataclass
class FlightResult:
    """What :func:`fly` measured; ``summary`` is the JSON object ``pmrac-mav fly --json`` prints."""

    summary: dict
    log_dir: Path
    truth_log: Path
    companion_log: Path
    companion_stats: dict = field(default_factory=dict)
    sitl_stats: dict = field(default_factory=dict)


def output_dir(log_dir, prefix: str) -> tuple[tempfile.TemporaryDirectory | None, Path]:
    """Where a flight writes its logs: ``log_dir`` (created), or a temporary directory named
    ``prefix...`` when None (returned too, so the caller can clean it up)."""
    if log_dir is None:
        tmp = tempfile.TemporaryDirectory(prefix=prefix)
        return tmp, Path(tmp.name)
    out = Path(log_dir)
    out.mkdir(parents=True, exist_ok=True)
    return None, out


def stop_child(p: subprocess.Popen, sig=signal.SIGINT, wait_s: float = STOP_WAIT_S) -> None:
    """End a child process we started, by its PID: ``sig`` first, SIGKILL if it does not exit
    within ``wait_s``; a process already gone is fine."""
    if p.poll() is None:
        try:
            os.kill(p.pid, sig)
            p.wait(wait_s)
        except subprocess.TimeoutExpired:
            os.kill(p.pid, signal.SIGKILL)
            p.wait(wait_s)
        except ProcessLookupError:
            pass


class _Child:
    """One child process, output to a file, ended by PID."""

    def __init__(self, name: str, args: list[str], out: Path):
        self.name = name
        self.out = out
        self._fh = out.open("w")
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.p = subprocess.Popen([sys.executable, "-m", "pmrac_mav.cli", *args], stdout=self._fh,
                                  stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env)

    @property
    def pid(self) -> int:
        return self.p.pid

    def running(self) -> bool:
        return self.p.poll() is None

    def stop(self, sig=signal.SIGINT, wait_s: float = STOP_WAIT_S) -> int:
        """End the process: ``sig`` first, SIGKILL if it does not exit within ``wait_s``."""
        stop_child(self.p, sig, wait_s)
        self._fh.close()
        return self.p.wait()

    def tail(self, n: int = 1500) -> str:
        try:
            return self.out.read_text()[-n:]
        except OSError:
            return ""

    def last_line(self) -> str:
        lines = [ln for ln in self.tail(4000).splitlines() if ln.strip()]
        return lines[-1] if lines else f"{self.name} exited"


def flight_span(scenario, duration_s: float | None = None) -> tuple[float, float]:
    """(scenario seconds to fly, reference seconds the companion flies) for ``scenario``."""
    d = scenario.duration_s if duration_s is None else float(duration_s)
    if not (math.isfinite(d) and d > 0.0):
        raise ValueError(f"duration must be > 0 s, got {duration_s!r}")
    climb = 0.0 if scenario.initial.on_ground else scenario.reference.takeoff_s
    return d, d + climb


def fly(scenario_path: str | Path, *, controller: str = DEFAULT_CONTROLLER, lockstep: bool = True,
        log_dir: str | Path | None = None, duration_s: float | None = None, seed: int | None = None,
        perfect_sensors: bool = False, gcs_url: str | None = None, wall_timeout_s: float | None = None,
        sitl_args: tuple = (), run_args: tuple = (), output: str = "actuators-mavlink",
        signing_key_file: str | Path | None = None, say=None) -> FlightResult:
    """Fly ``scenario_path`` over loopback UDP MAVLink; see the module docstring.

    Raises ``ValueError`` / ``ConfigError`` on bad input (before starting
    anything) and :class:`FlyError` if a process fails or the flight does not
    finish within ``wall_timeout_s`` (default: a generous bound from the
    duration). Both processes are always ended before it returns.
    """
    from ..config.scenario import load_scenario
    from ..link.transport import free_udp_port, parse_url
    from ..resources import find_scenario
    from .config import OUTPUTS

    say = say or (lambda text: None)
    if output not in OUTPUTS:
        raise ValueError(f"--output must be one of {', '.join(OUTPUTS)}, got {output!r}")
    path = find_scenario(scenario_path)
    sc = load_scenario(path)
    scen_s, flight_s = flight_span(sc, duration_s)
    if gcs_url:
        parse_url(gcs_url)
    tmp, out = output_dir(log_dir, "pmrac-fly-")
    truth, comp_log = out / "truth.csv", out / "companion.csv"
    sitl_stats, comp_stats = out / "sitl_stats.json", out / "companion_stats.json"
    for f in (truth, comp_log, sitl_stats, comp_stats):
        if f.exists():
            f.unlink()
    port = free_udp_port()
    ls = ["--lockstep"] if lockstep else []
    s_args = ["sitl", *ls, "--scenario", str(path), "--connect", f"udpout:127.0.0.1:{port}",
              "--log", str(truth), "--stats", str(sitl_stats)]
    o_args = ["--output", output]
    if output == "actuators-dds":
        domain = 100 + os.getpid() % 100  # one DDS domain per run: parallel flights do not meet
        s_args += ["--dds-domain", str(domain)]
        o_args += ["--dds-domain", str(domain)]
        # the companion speaks DDS: the SITL's MAVLink link on this port is the tool port (inject, profile play)
        s_args[s_args.index(f"udpout:127.0.0.1:{port}")] = f"udpin:127.0.0.1:{port}"
    if signing_key_file is not None:
        key_arg = ["--signing-key", str(Path(signing_key_file).resolve())]
        s_args += key_arg
        o_args += key_arg
    if gcs_url:
        s_args += ["--connect", gcs_url]
    if seed is not None:
        s_args += ["--seed", str(int(seed))]
    if perfect_sensors:
        s_args += ["--perfect-sensors"]
    c_args = ["run", *ls, "--connect", f"udpin:127.0.0.1:{port}", "--scenario", str(path),
              "--controller", controller, "--arm", "--offboard", "--flight-duration", repr(flight_s),
              "--log", str(comp_log), "--stats", str(comp_stats), "--on-exit", "land", *o_args]
    if wall_timeout_s is None:
        per = LOCKSTEP_WALL_PER_SIM_S if lockstep else REALTIME_WALL_PER_SIM_S
        wall_timeout_s = STARTUP_WALL_S + per * (flight_s + 5.0)
    sitl = comp = None
    try:
        sitl = _Child("sitl", s_args + list(sitl_args), out / "sitl.out")
        comp = _Child("companion", c_args + list(run_args), out / "companion.out")
        say(f"sitl pid {sitl.pid}, companion pid {comp.pid}, udp port {port}, logs in {out}")
        deadline = time.monotonic() + wall_timeout_s
        progress = _Progress(truth, scen_s, say)
        while comp.running():
            if not sitl.running():
                raise FlyError(f"the SITL exited ({sitl.p.returncode}) during the flight: {sitl.last_line()}")
            if time.monotonic() > deadline:
                raise FlyError(f"the flight did not finish within {wall_timeout_s:.0f} s of wall time")
            progress.poll()
            time.sleep(POLL_S)
        rc = comp.stop()
        if rc != 0:
            raise FlyError(f"the companion exited with status {rc}: {comp.last_line()}")
        rc = sitl.stop(signal.SIGINT)
        if rc != 0:
            raise FlyError(f"the SITL exited with status {rc}: {sitl.last_line()}")
    finally:
        for child in (comp, sitl):
            if child is not None:
                child.stop(signal.SIGTERM if child is comp else signal.SIGINT)
    cst = json.loads(comp_stats.read_text()) if comp_stats.is_file() else {}
    sst = json.loads(sitl_stats.read_text()) if sitl_stats.is_file() else {}
    if not cst.get("flew"):
        raise FlyError(f"the companion did not fly ({cst.get('reason', 'no statistics written')})")
    summary = summarise(sc, truth, scen_s, cst, sst, controller=controller, lockstep=lockstep)
    summary["log_dir"] = None if tmp is not None else str(out)
    res = FlightResult(summary=summary, log_dir=out, truth_log=truth, companion_log=comp_log,
                       companion_stats=cst, sitl_stats=sst)
    if tmp is not None:
        tmp.cleanup()
    return res


class _Progress:
    """Progress lines while flying (every :data:`PROGRESS_EVERY_S` of wall time, from the SITL's truth
    log tail): scenario time, real-time factor, estimated time left."""

    def __init__(self, truth: Path, scen_s: float, say):
        self.truth, self.scen_s, self.say = truth, scen_s, say
        self.start = time.monotonic()
        self.next = self.start + PROGRESS_EVERY_S
        self.col: int | None = None
        self.first: tuple[float, float] | None = None   # (wall, scenario time) of the first reading

    def _scenario_time(self) -> float | None:
        try:
            with self.truth.open("rb") as fh:
                if self.col is None:
                    header = fh.readline().decode("ascii", "replace").strip().split(",")
                    if "scenario_t_s" not in header:
                        return None
                    self.col = header.index("scenario_t_s")
                fh.seek(0, 2)
                size = fh.tell()
                fh.seek(max(0, size - 4096))
                lines = fh.read().decode("ascii", "replace").splitlines()
        except OSError:
            return None
        for line in reversed(lines[1:] if len(lines) > 1 else []):
            cells = line.split(",")
            if len(cells) > self.col:
                try:
                    v = float(cells[self.col])
                except ValueError:
                    continue
                return v if math.isfinite(v) else None
        return None

    def poll(self) -> None:
        now = time.monotonic()
        if now < self.next:
            return
        self.next = now + PROGRESS_EVERY_S
        t = self._scenario_time()
        if t is None or t < 0.0:
            self.say(f"{now - self.start:.0f} s: starting up / taking off")
            return
        if self.first is None:
            self.first = (now, t)
            self.say(f"scenario t = {t:.1f} / {self.scen_s:g} s")
            return
        w0, t0 = self.first
        rtf = (t - t0) / (now - w0) if now > w0 and t > t0 else None
        eta = (self.scen_s - t) / rtf if rtf else None
        self.say(f"scenario t = {t:.1f} / {self.scen_s:g} s"
                 + (f", {rtf:.1f}x real time, about {eta:.0f} s left" if rtf and eta is not None else ""))


# --------------------------------------------------------------------------- logs
TRUTH_ALIASES = {"pos_n_m": "pos_n", "pos_e_m": "pos_e", "pos_d_m": "pos_d", "vel_n_m_s": "vel_n",
                 "vel_e_m_s": "vel_e", "vel_d_m_s": "vel_d", "wind_n_m_s": "wind_n", "wind_e_m_s": "wind_e",
                 "wind_d_m_s": "wind_d",
                 **{f"lambda_{i}": f"lambda_true_{i}" for i in range(1, 5)},
                 **{f"cmd_{i}": f"motor_cmd_{i}" for i in range(1, 5)},
                 **{f"thrust_{i}_n": f"thrust_act_{i}" for i in range(1, 5)}}
"""Older SITL truth-log column names -> the shared flight-log vocabulary (:mod:`pmrac_mav.sim.log`)."""


def truth_row(row: dict) -> dict:
    """A truth-log CSV row with the shared column names (older names are renamed)."""
    return {TRUTH_ALIASES.get(k, k): v for k, v in row.items()}


def read_truth(path: str | Path) -> dict[str, np.ndarray]:
    """The SITL truth log as columns with the shared names (numbers as float; ``mode`` as strings)."""
    with Path(path).open(newline="") as fh:
        rows = [truth_row(r) for r in csv.DictReader(fh)]
    if not rows:
        return {}
    out = {}
    for k in rows[0]:
        if k == "mode":
            out[k] = np.array([r[k] for r in rows])
        else:
            out[k] = np.array([float(r[k]) if r[k] not in ("", None) else math.nan for r in rows])
    return out


def scenario_reference(sc):
    """The reference as a function of scenario time (what the companion flies, see module doc)."""
    from ..model.trajectory import Trajectory

    if sc.initial.on_ground:
        return Trajectory.from_scenario(sc)
    return Trajectory.from_config(sc.reference, None)


def truth_on_scenario_time(truth: dict, t_end_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(scenario times, true NED positions) of the truth log rows in ``[0, t_end_s]``."""
    s = truth.get("scenario_t_s")
    if s is None:
        return np.zeros(0), np.zeros((0, 3))
    m = np.isfinite(s) & (s >= -1e-6) & (s <= t_end_s + 1e-6)
    pos = np.column_stack([truth[k][m] for k in ("pos_n", "pos_e", "pos_d")])
    return s[m], pos


def tracking_summary(sc, truth: dict, t: np.ndarray, pos: np.ndarray, scen_s: float) -> dict:
    """Tracking metrics of a flown scenario from its truth log on scenario time (``t``, ``pos`` of
    :func:`truth_on_scenario_time`, not empty): the keys of INTERFACES §5 that ``pmrac-mav sim``
    reports (peak/RMS error, post-event peak, settling time) and the final true efficiencies."""
    from ..sim.metrics import SETTLE_BAND_M, settle_time

    err = pos - scenario_reference(sc).sample(t)[:, 0:3]
    norm = np.linalg.norm(err, axis=1)
    times = sorted({e.t_s for e in sc.events})
    first, last = (times[0], times[-1]) if times else (None, None)
    m = np.isfinite(truth["scenario_t_s"]) & (truth["scenario_t_s"] <= scen_s + 1e-6)
    return {
        "pos_err_peak_m": float(norm.max()),
        "pos_err_rms_m": float(np.sqrt(np.mean(norm ** 2))),
        "pos_err_peak_ned_m": np.abs(err).max(axis=0).tolist(),
        "post_event_peak_m": (float(norm[t >= first].max()) if first is not None and np.any(t >= first)
                              else None),
        "settle_s": settle_time(t, norm, last if last is not None else 0.0, SETTLE_BAND_M),
        "lambda_true_final": [float(truth[f"lambda_true_{i}"][m][-1]) for i in range(1, 5)],
    }


def summarise(sc, truth_path: Path, scen_s: float, cst: dict, sst: dict, *, controller: str,
              lockstep: bool) -> dict:
    """The ``fly`` summary: metrics on scenario time from the truth log, plus process figures."""
    truth = read_truth(truth_path) if Path(truth_path).is_file() else {}
    t, pos = truth_on_scenario_time(truth, scen_s)
    out: dict = {"scenario": sc.name, "controller": controller, "clock": "lockstep" if lockstep else "real time",
                 "output": cst.get("output"), "layers": cst.get("layers"),
                 "duration_s": float(t[-1]) if t.size else 0.0}
    if t.size:
        out.update(tracking_summary(sc, truth, t, pos, scen_s))
        m = np.isfinite(truth["scenario_t_s"]) & (truth["scenario_t_s"] <= scen_s + 1e-6)
        modes = truth["mode"][m]
        out["crashed"] = bool(sst.get("crashed", False))
        out["left_offboard"] = bool(np.any(modes[np.isfinite(truth["scenario_t_s"][m])] != "OFFBOARD"))
    est = cst.get("estimates_final") or {}
    adaptive = controller != "baseline"
    # rates-mavlink: PX4 allocates, the effectiveness is not estimated (λ̂ stays at its initial 1)
    out["lambda_hat_final"] = est.get("lambda_hat") if adaptive and cst.get("output") != "rates-mavlink" else None
    out["theta_d_pos_hat_final_n"] = est.get("theta_d_pos_n") if adaptive else None
    if t.size:
        out.update(rotor_loss_summary(sc, truth, scen_s, est))
    out.update(process_figures(cst, sst))
    return out


_ROTOR_LOSS_COLUMNS = ("t_s", "pos_n", "pos_e", "pos_d", "vel_d", "roll", "pitch",
                       "lambda_true_1", "lambda_true_2", "lambda_true_3", "lambda_true_4")


def rotor_loss_summary(sc, truth: dict, scen_s: float, est: dict) -> dict:
    """:func:`pmrac_mav.sim.metrics.rotor_loss_metrics` of a flown scenario: the truth log on the SITL's
    clock (the clock of the companion's samples, so the detection time compares) and the companion's
    final estimates (``est``: :meth:`Estimates.as_dict`).  The loss time is the scenario's first
    complete-loss event (``motor_off`` or efficiency 0) on the SITL clock."""
    from types import SimpleNamespace

    from ..sim.log import FlightLog
    from ..sim.metrics import rotor_loss_metrics

    s = truth["scenario_t_s"]
    m = np.isfinite(s) & (s >= -1e-6) & (s <= scen_s + 1e-6)
    log = FlightLog(np.column_stack([truth[c][m] for c in _ROTOR_LOSS_COLUMNS]), {}, _ROTOR_LOSS_COLUMNS)
    e = SimpleNamespace(rotor_loss_events=est.get("rotor_loss_events", 0), rotor_lost=est.get("rotor_lost", 0),
                        failure_mode=est.get("failure_mode", False), rotor_loss_t_s=est.get("rotor_loss_t_s"))
    losses = [ev.t_s for ev in sc.events if ev.type == "motor_off"
              or (ev.type == "rotor" and ev.efficiency <= 0.0 and ev.ramp_s <= 0.0)]
    loss_t = None
    if losses and np.any(m):
        loss_t = float(np.median(truth["t_s"][m] - s[m])) + min(losses)  # SITL clock = scenario time + origin
    return rotor_loss_metrics(log, e, loss_t_s=loss_t)


def process_figures(cst: dict, sst: dict) -> dict:
    """The ``fly`` summary's process figures from the companion's (``cst``) and the SITL's (``sst``,
    empty when there is none) stats: real-time factor, latency, setpoints, flight time, memory."""
    clat = cst.get("latency_ms") or {}
    slat = sst.get("latency_ms") or {}
    return {
        "realtime_factor": cst.get("flight_realtime_factor") or cst.get("realtime_factor"),
        "latency_p50_us": clat["p50"] * 1e3 if "p50" in clat else None,
        "latency_p99_us": clat["p99"] * 1e3 if "p99" in clat else None,
        "latency_sitl_p50_us": slat["p50"] * 1e3 if "p50" in slat else None,
        "latency_sitl_p99_us": slat["p99"] * 1e3 if "p99" in slat else None,
        "setpoints": (cst.get("counters") or {}).get("setpoints", 0),
        "flight_sim_s": cst.get("flight_sim_s"),
        "flight_wall_s": cst.get("flight_wall_s"),
        "companion_peak_rss_mb": cst.get("peak_rss_mb"),
        "sitl_peak_rss_mb": sst.get("peak_rss_mb"),
        "lockstep_timeouts": sst.get("lockstep_timeouts"),
    }


def format_summary(s: dict) -> str:
    """Readable lines for the terminal."""

    def f(v, unit="", nd=3):
        if v is None:
            return "-"
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(f"{x:.{nd}f}" for x in v) + "]" + unit
        return f"{v:.{nd}f}{unit}"

    rows = [
        ("scenario", f"{s['scenario']} ({s['controller']}, {s['clock']}, output {s.get('output') or '-'})"),
        ("on the companion", ", ".join(s.get("layers") or []) or "-"),
        ("flown", f"{f(s.get('duration_s'), ' s', 2)} of scenario time"
                  + (f" in {s['flight_wall_s']:.1f} s wall ({s['realtime_factor']:.1f}x real time)"
                     if s.get("flight_wall_s") and s.get("realtime_factor") else "")),
        ("position error peak (truth)", f"{f(s.get('pos_err_peak_m'), ' m')}  (N, E, D: "
                                        f"{f(s.get('pos_err_peak_ned_m'), ' m')})"),
        ("position error RMS (truth)", f(s.get("pos_err_rms_m"), " m")),
        ("peak after first event", f(s.get("post_event_peak_m"), " m")),
        ("settled (<0.1 m) after last event", f(s.get("settle_s"), " s", 2)),
        ("true efficiency, final", f(s.get("lambda_true_final"))),
        ("estimated diag(Λ̂), final", f(s.get("lambda_hat_final"))),
        ("θ̂_d,pos final (N, NED)", f(s.get("theta_d_pos_hat_final_n"))),
        ("telemetry -> setpoint, companion", f"p50 {f(s.get('latency_p50_us'), ' µs', 0)}, "
                                             f"p99 {f(s.get('latency_p99_us'), ' µs', 0)}"),
        ("sample -> setpoint, seen by the SITL", f"p50 {f(s.get('latency_sitl_p50_us'), ' µs', 0)}, "
                                                 f"p99 {f(s.get('latency_sitl_p99_us'), ' µs', 0)}"),
        ("peak memory (companion, SITL)", f"{f(s.get('companion_peak_rss_mb'), ' MB', 0)}, "
                                          f"{f(s.get('sitl_peak_rss_mb'), ' MB', 0)}"),
    ]
    if s.get("log_dir"):
        rows.append(("logs", s["log_dir"]))
    w = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{w}}  {v}" for k, v in rows)
