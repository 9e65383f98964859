"""The MAVLink benchmark: lockstep real-time factor, telemetry -> setpoint latency, memory.

:func:`run_mavlink_benchmark` flies a scenario with :func:`pmrac_mav.runtime.fly.fly`:
``pmrac-mav sitl --lockstep`` and ``pmrac-mav run`` (hierarchical P-MRAC) as
two processes on one loopback UDP port, at the scenario's controller rates
(500 Hz inner loop by default), and reports:

- ``lockstep_rtf``: simulated seconds per wall second over the flight
  (reference time zero to the last attitude sample, companion clocks);
- ``latency_p50_us`` / ``latency_p99_us``: inside the companion, from the
  telemetry datagram being read off the socket to the setpoint datagram
  handed to it (decoding, checks, both controller loops, encoding);
- ``latency_sitl_p50_us`` / ``latency_sitl_p99_us``: as the SITL sees it,
  ATTITUDE_QUATERNION sent to the SET_ACTUATOR_CONTROL_TARGET answering it
  read (both UDP hops, the companion, and the SITL's own loop);
- ``companion_peak_rss_mb`` / ``sitl_peak_rss_mb``: peak resident memory of
  each process (``getrusage`` in the process, at its exit);
- ``inner_hz``: setpoints per simulated second (measured), ``simulated_s``,
  ``wall_s``, ``lockstep_timeouts`` (0 on a healthy run).

``pmrac-mav bench`` calls it with the 60 s thesis scenario. As a script::

    python -m pmrac_mav.runtime.benchmark [SCENARIO] [--duration S] [--realtime] [--json]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys

DEFAULT_SCENARIO = "thesis_rotor3_wind"
BENCH_CONTROLLER = "hierarchical"
KEYS = ("lockstep_rtf", "latency_p50_us", "latency_p99_us", "latency_sitl_p50_us", "latency_sitl_p99_us",
        "companion_peak_rss_mb", "sitl_peak_rss_mb", "inner_hz", "simulated_s", "wall_s")


def run_mavlink_benchmark(scenario_path: str, duration_s: float | None = None, *, lockstep: bool = True,
                          controller: str = BENCH_CONTROLLER) -> dict:
    """Fly ``scenario_path`` (its first ``duration_s`` seconds) over UDP and measure (module docstring).

    Raises :class:`pmrac_mav.runtime.fly.FlyError` if the flight fails; the
    processes are ended either way.
    """
    from ..config.scenario import load_scenario
    from .fly import fly

    sc = load_scenario(scenario_path)
    res = fly(scenario_path, controller=controller, lockstep=lockstep, duration_s=duration_s)
    s = res.summary
    sim = float(s.get("flight_sim_s") or 0.0)
    wall = float(s.get("flight_wall_s") or 0.0)
    out = {
        "scenario": sc.name,
        "controller": controller,
        "clock": "lockstep" if lockstep else "real time",
        "lockstep_rtf": sim / wall if wall > 0 else math.nan,
        "latency_p50_us": _num(s.get("latency_p50_us")),
        "latency_p99_us": _num(s.get("latency_p99_us")),
        "latency_sitl_p50_us": _num(s.get("latency_sitl_p50_us")),
        "latency_sitl_p99_us": _num(s.get("latency_sitl_p99_us")),
        "companion_peak_rss_mb": _num(s.get("companion_peak_rss_mb")),
        "sitl_peak_rss_mb": _num(s.get("sitl_peak_rss_mb")),
        "inner_hz": _inner_hz(res.companion_stats),
        "inner_hz_configured": float(sc.controller_rates.inner_hz),
        "simulated_s": sim,
        "wall_s": wall,
        "lockstep_timeouts": int(s.get("lockstep_timeouts") or 0),
        "pos_err_rms_m": _num(s.get("pos_err_rms_m")),
        "cpus": os.cpu_count(),
    }
    if not lockstep:
        out["realtime_factor"] = out.pop("lockstep_rtf")
    return out


def _num(v) -> float:
    return float(v) if v is not None else math.nan


def _inner_hz(cst: dict) -> float:
    """Attitude samples answered per simulated second over the whole run."""
    n = (cst.get("counters") or {}).get("setpoints", 0)
    span = cst.get("sim_span_s") or 0.0
    return n / span if span > 0 else math.nan


def format_result(r: dict) -> str:
    rtf = r.get("lockstep_rtf", r.get("realtime_factor"))
    return (f"{r['scenario']} ({r['controller']}, {r['clock']}, {r['inner_hz']:.0f} Hz inner loop, "
            f"{r['cpus']} CPUs): {r['simulated_s']:.1f} s simulated in {r['wall_s']:.1f} s wall = "
            f"{rtf:.2f}x real time\n"
            f"  telemetry -> setpoint inside the companion: p50 {r['latency_p50_us']:.0f} µs, "
            f"p99 {r['latency_p99_us']:.0f} µs\n"
            f"  sample -> setpoint seen by the SITL:        p50 {r['latency_sitl_p50_us']:.0f} µs, "
            f"p99 {r['latency_sitl_p99_us']:.0f} µs\n"
            f"  peak memory: companion {r['companion_peak_rss_mb']:.0f} MB, SITL {r['sitl_peak_rss_mb']:.0f} MB; "
            f"lockstep timeouts {r['lockstep_timeouts']}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m pmrac_mav.runtime.benchmark",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("scenario", nargs="?", default=DEFAULT_SCENARIO, help=f"default {DEFAULT_SCENARIO}")
    ap.add_argument("--duration", type=float, metavar="S", help="fly only the first S s of the scenario")
    ap.add_argument("--controller", default=BENCH_CONTROLLER, choices=("baseline", "unified", "hierarchical"))
    ap.add_argument("--realtime", action="store_true", help="also fly with the real-time clock")
    ap.add_argument("--json", action="store_true", help="print JSON")
    a = ap.parse_args(argv)
    runs = [run_mavlink_benchmark(a.scenario, a.duration, controller=a.controller)]
    if a.realtime:
        runs.append(run_mavlink_benchmark(a.scenario, a.duration, lockstep=False, controller=a.controller))
    print(json.dumps(runs if a.realtime else runs[0], indent=1) if a.json
          else "\n".join(format_result(r) for r in runs))
    return 0


if __name__ == "__main__":
    sys.exit(main())
