"""``pmrac-mav bench``: speed of the controller, the plant and the closed loops, on this machine.

Every figure is measured here, now, with several repetitions; medians and
99th percentiles of individually timed calls.  The controller and plant
steps are timed the way the companion and the SITL call them: one compiled
kernel call from Python per sample (``perf_counter_ns`` around each call, so
the ~0.1 µs of the clock itself is included).  The in-process closed loop is
a 60 s thesis scenario at 1 kHz physics.  The MAVLink figures come from the
runtime's own benchmark (SITL and companion as separate processes over UDP)
when it is available, and the RotorPy comparison when the optional ``bench``
extra is installed (``pip install -e '.[bench]'``).
"""

from __future__ import annotations

import json
import os
import platform
import sys
import time

import numpy as np

from .core.constants import G

DEFAULT_SCENARIO = "thesis_rotor3_wind"
DEFAULT_CALLS = 20000
DEFAULT_REPS = 5
ROTORPY_SIM_S = 5.0
CONTROLLER_CASES = (("baseline", "symmetric"), ("unified", "diagonal"), ("hierarchical", "diagonal"),
                    ("hierarchical", "full"), ("hierarchical", "symmetric"))
TARGETS = {
    "controller_hierarchical_median_us": 5.0,
    "controller_hierarchical_p99_us": 20.0,
    "plant_step_median_us": 3.0,
    "closed_loop_rtf": 200.0,
    "closed_loop_outside_kernel_ms": 10.0,
    "closed_loop_outside_kernel_cpu_ms": 10.0,
    "rotorpy_ratio": 300.0,
    "lockstep_rtf": 5.0,
    "latency_p50_us": 100.0,
    "latency_p99_us": 1000.0,
    "dds_lockstep_rtf": 1.0,
    "dds_latency_p50_us": 200.0,
    "dds_latency_p99_us": 2000.0,
}


def _stats(samples_ns) -> dict:
    a = np.asarray(samples_ns, dtype=float) / 1000.0
    return {"median_us": float(np.median(a)), "p99_us": float(np.percentile(a, 99)),
            "mean_us": float(a.mean())}


def _vehicle():
    from .config.vehicle import load_vehicle

    return load_vehicle()  # the bundled default vehicle


def bench_controller(calls: int = DEFAULT_CALLS) -> dict:
    """Median/p99 of one inner step (attitude + rate + P-MRAC + allocation) and one outer step."""
    from dataclasses import replace

    from .config.controller import ControllerConfig
    from .controller import Controller
    from .core.step import inner_step, outer_step

    vehicle = _vehicle()
    rng = np.random.default_rng(0)
    out = {}
    clock = time.perf_counter_ns
    for arch, param in CONTROLLER_CASES:
        base = ControllerConfig()
        cfg = replace(base, adaptive=replace(base.adaptive, parametrisation=param))
        c = Controller(vehicle, cfg, arch)
        c.set_reference([0.0, 0.0, -2.0])
        S, P, ref, mix = c.S, c.P, c._ref, c._mix
        q = np.array([1.0, 0.0, 0.0, 0.0])
        pos = np.array([0.0, 0.0, -2.0])
        vel = np.zeros(3)
        w_noise = rng.normal(scale=0.01, size=(calls, 3))
        w = np.zeros(3)
        t_in = np.empty(calls, dtype=np.int64)
        t_out = []
        t = 0.0
        for k in range(-200, calls):  # the first 200 warm caches and the JIT
            t += 0.002
            w[:] = w_noise[k % calls]
            if k % 5 == 0:
                a = clock()
                outer_step(S, P, t, pos, vel, q, ref)
                b = clock()
                if k >= 0:
                    t_out.append(b - a)
            a = clock()
            inner_step(S, P, t, q, w, mix)
            b = clock()
            if k >= 0:
                t_in[k] = b - a
        out[f"{arch}/{param}"] = {"inner": _stats(t_in), "outer": _stats(t_out)}
    return out


def bench_plant(calls: int = DEFAULT_CALLS) -> dict:
    """One RK4 physics step (1 kHz) called from Python, and per step inside the compiled advance loop."""
    from sitl.plant import Plant

    p = Plant(_vehicle(), seed=0, initial_pos_ned=(0.0, 0.0, -2.0))
    hover = np.full(4, G / 4)
    p.reset((0.0, 0.0, -2.0), 0.0, motor_thrust_n=hover)
    from sitl.dynamics import rk4_step

    zero3 = np.zeros(3)
    clock = time.perf_counter_ns
    samples = np.empty(calls, dtype=np.int64)
    for k in range(-200, calls):
        a = clock()
        rk4_step(p.x, hover, p.lam, zero3, zero3, zero3, p.prm, p.dt_s, p.work)
        b = clock()
        if k >= 0:
            samples[k] = b - a
    res = {"python_call": _stats(samples)}
    n = 100000
    p.step(hover, 10)
    a = time.perf_counter()
    p.step(hover, n)
    res["compiled_loop_us_per_step"] = (time.perf_counter() - a) / n * 1e6
    return res


def bench_closed_loop(scenario: str = DEFAULT_SCENARIO, reps: int = DEFAULT_REPS,
                      architecture: str = "hierarchical") -> dict:
    """Real-time factor (simulated s per wall s) of the in-process closed loop, and the time of a
    ``simulate`` call spent outside its compiled kernel (set-up, events, wind noise blocks, metrics)."""
    from .config.scenario import load_scenario
    from .sim.runner import simulate

    sc = load_scenario(scenario)
    simulate(sc, architecture, duration_s=1.0)  # compile / load the cache
    rtf, outside, outside_cpu = [], [], []
    for _ in range(reps):
        a, c = time.perf_counter(), time.thread_time()
        r = simulate(sc, architecture)
        outside.append(1e3 * (time.perf_counter() - a - r.kernel_s))
        outside_cpu.append(1e3 * (time.thread_time() - c - r.kernel_cpu_s))
        rtf.append(r.log.t[-1] / r.wall_s)
    return {"scenario": sc.name, "architecture": architecture, "physics_rate_hz": sc.physics_rate_hz,
            "simulated_s": sc.duration_s, "rtf_median": float(np.median(rtf)), "rtf_all": rtf,
            "outside_kernel_ms_median": float(np.median(outside)), "outside_kernel_ms_all": outside,
            "outside_kernel_cpu_ms_median": float(np.median(outside_cpu)), "outside_kernel_cpu_ms_all": outside_cpu}


def bench_startup(reps: int = 3) -> dict:
    """Wall time of a fresh process that flies 0.1 s (kernels loaded from the on-disk cache)."""
    import subprocess
    import sys

    cmd = [sys.executable, "-m", "pmrac_mav.cli", "sim", "hover", "--duration", "0.1", "--json", "-q"]
    subprocess.run(cmd, check=True, capture_output=True, timeout=600)  # make sure the cache is warm
    walls = []
    for _ in range(reps):
        a = time.perf_counter()
        subprocess.run(cmd, check=True, capture_output=True, timeout=600)
        walls.append(time.perf_counter() - a)
    return {"warm_start_s": float(np.median(walls))}


def bench_rotorpy(sim_s: float = ROTORPY_SIM_S) -> dict | None:
    """The same hover in RotorPy (its SE3 controller, PX4 SIH quad-X preset) at 1 kHz, if installed."""
    try:
        from rotorpy.controllers.quadrotor_control import SE3Control
        from rotorpy.environments import Environment
        from rotorpy.trajectories.hover_traj import HoverTraj
        from rotorpy.vehicles.multirotor import Multirotor
        from rotorpy.vehicles.px4_sihsim_quadx_params import quad_params
    except ImportError:
        return None
    env = Environment(vehicle=Multirotor(quad_params), controller=SE3Control(quad_params),
                      trajectory=HoverTraj(), sim_rate=1000)
    a = time.perf_counter()
    env.run(t_final=sim_s, terminate=False, plot=False, animate_bool=False, verbose=False)
    wall = time.perf_counter() - a
    return {"simulated_s": sim_s, "wall_s": wall, "rtf": sim_s / wall}


def bench_mavlink(scenario: str = DEFAULT_SCENARIO) -> dict | None:
    """Lockstep UDP MAVLink real-time factor, companion latency and memory (runtime benchmark)."""
    try:
        from .runtime.benchmark import run_mavlink_benchmark
    except ImportError:
        return None
    return run_mavlink_benchmark(scenario)


def bench_dds(scenario: str = DEFAULT_SCENARIO) -> dict | None:
    """Lockstep uXRCE-DDS real-time factor and companion latency (None without the dds extra)."""
    from .link.dds.bench import run_dds_benchmark
    return run_dds_benchmark(scenario)


def bench_campaign(draws: int = 20) -> dict | None:
    """The campaign machinery (``pmrac-mav campaign --bench``, one round of ``draws`` draws), if its extra is installed."""
    try:
        import pyarrow  # noqa: F401
    except ImportError:
        return None
    from .campaign.bench import run_bench as run_campaign_bench

    return run_campaign_bench(draws=draws, rounds=1)


def run_bench(reps: int = DEFAULT_REPS, calls: int = DEFAULT_CALLS, scenario: str = DEFAULT_SCENARIO,
              mavlink: bool = True, rotorpy: bool = True, say=None, dds: bool | None = None,
              campaign: bool = False) -> dict:
    """All benchmarks; ``say`` (optional) gets one progress line per stage with its wall time."""
    from .jit import JIT_ENABLED

    say = say or (lambda text: None)
    dds = mavlink if dds is None else dds  # both are multi-process flights; --no-mavlink skips both
    stages = ["controller", "plant", "closed_loop", "startup"] + (["rotorpy"] if rotorpy else []) + (
        ["mavlink"] if mavlink else []) + (["dds"] if dds else []) + (["campaign"] if campaign else [])
    t_start = time.perf_counter()
    if JIT_ENABLED:
        from .jit import is_cached
        from .sim.runner import closed_loop

        if not is_cached(closed_loop):
            say("compiling kernels (first run only, typically 15-60 s; excluded from every figure)")

    def stage(name, fn, *a):
        i = stages.index(name) + 1
        say(f"[{i}/{len(stages)}] {name} ... (elapsed {time.perf_counter() - t_start:.0f} s)")
        return fn(*a)

    res = {
        "machine": {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
                    "cpus": os.cpu_count(), "python": platform.python_version(), "jit": JIT_ENABLED},
        "controller": stage("controller", bench_controller, calls),
        "plant": stage("plant", bench_plant, calls),
        "closed_loop": stage("closed_loop", bench_closed_loop, scenario, reps),
        "startup": stage("startup", bench_startup),
    }
    res["rotorpy"] = stage("rotorpy", bench_rotorpy) if rotorpy else None
    if res["rotorpy"]:
        res["rotorpy"]["ratio"] = res["closed_loop"]["rtf_median"] / res["rotorpy"]["rtf"]
    res["mavlink"] = stage("mavlink", bench_mavlink, scenario) if mavlink else None
    res["dds"] = stage("dds", bench_dds, scenario) if dds else None
    res["campaign"] = stage("campaign", bench_campaign) if campaign else None
    say(f"done in {time.perf_counter() - t_start:.0f} s")
    res["targets"] = _check_targets(res)
    return res


def _check_targets(res: dict) -> dict:
    h = res["controller"]["hierarchical/symmetric"]["inner"]
    checks = {
        "controller_hierarchical_median_us": (h["median_us"], "<="),
        "controller_hierarchical_p99_us": (h["p99_us"], "<="),
        "plant_step_median_us": (res["plant"]["python_call"]["median_us"], "<="),
        "closed_loop_rtf": (res["closed_loop"]["rtf_median"], ">="),
        "closed_loop_outside_kernel_ms": (res["closed_loop"]["outside_kernel_ms_median"], "<="),
        "closed_loop_outside_kernel_cpu_ms": (res["closed_loop"]["outside_kernel_cpu_ms_median"], "<="),
    }
    if res.get("rotorpy"):
        checks["rotorpy_ratio"] = (res["rotorpy"]["ratio"], ">=")
    m = res.get("mavlink") or {}
    if "lockstep_rtf" in m:
        checks["lockstep_rtf"] = (m["lockstep_rtf"], ">=")
    if "latency_p50_us" in m:
        checks["latency_p50_us"] = (m["latency_p50_us"], "<=")
        checks["latency_p99_us"] = (m["latency_p99_us"], "<=")
    d = res.get("dds") or {}
    if "lockstep_rtf" in d:
        checks["dds_lockstep_rtf"] = (d["lockstep_rtf"], ">=")
        checks["dds_latency_p50_us"] = (d["latency_p50_us"], "<=")
        checks["dds_latency_p99_us"] = (d["latency_p99_us"], "<=")
    out = {}
    for k, (v, op) in checks.items():
        bar = TARGETS[k]
        ok = v <= bar if op == "<=" else v >= bar
        out[k] = {"value": v, "target": f"{op} {bar:g}", "met": bool(ok)}
    for k, t in ((res.get("campaign") or {}).get("targets") or {}).items():
        out[f"campaign_{k}"] = t
    return out


def format_table(res: dict) -> str:
    lines = [f"machine: {res['machine']['processor']}, {res['machine']['cpus']} CPUs, "
             f"Python {res['machine']['python']}, numba {'on' if res['machine']['jit'] else 'OFF'}", ""]
    lines.append("controller step, one compiled call from Python (µs)    median     p99")
    for name, r in res["controller"].items():
        lines.append(f"  inner  {name:<28s}                 {r['inner']['median_us']:7.2f} {r['inner']['p99_us']:7.2f}")
        lines.append(f"  outer  {name:<28s}                 {r['outer']['median_us']:7.2f} {r['outer']['p99_us']:7.2f}")
    p = res["plant"]
    lines.append(f"plant step (RK4, 1 kHz), call from Python (µs)        "
                 f"{p['python_call']['median_us']:7.2f} {p['python_call']['p99_us']:7.2f}")
    lines.append(f"plant step inside the compiled loop (µs/step)         {p['compiled_loop_us_per_step']:7.3f}")
    c = res["closed_loop"]
    lines.append(f"in-process closed loop, {c['scenario']} ({c['simulated_s']:.0f} s, "
                 f"{c['physics_rate_hz']:.0f} Hz physics): {c['rtf_median']:.0f}x real time; "
                 f"{c['outside_kernel_ms_median']:.1f} ms per flight outside the compiled kernel "
                 f"({c['outside_kernel_cpu_ms_median']:.1f} ms of CPU time)")
    lines.append(f"process start to first flight (warm kernel cache): {res['startup']['warm_start_s']:.2f} s")
    if res.get("rotorpy"):
        r = res["rotorpy"]
        lines.append(f"RotorPy hover at 1 kHz (SE3 controller): {r['rtf']:.2f}x real time; "
                     f"pmrac-mav / RotorPy = {r['ratio']:.0f}x")
    else:
        lines.append("RotorPy: not installed (pip install -e '.[bench]')")
    m = res.get("mavlink")
    if m:
        for k, v in m.items():
            lines.append(f"MAVLink {k}: {v:.4g}" if isinstance(v, float) else f"MAVLink {k}: {v}")
    else:
        lines.append("MAVLink lockstep benchmark: not available")
    if res.get("dds"):
        from .link.dds.bench import format_result as dds_format
        lines.append(dds_format(res["dds"]))
    else:
        lines.append("DDS lockstep benchmark: skipped or not available (pip install 'pmrac-mav[dds]')")
    if res.get("campaign"):
        from .campaign.bench import format_bench as campaign_format
        lines += ["", "campaign machinery (pmrac-mav campaign --bench, one round):", campaign_format(res["campaign"])]
    lines.append("")
    lines.append("targets:")
    for k, t in res["targets"].items():
        lines.append(f"  {k:<36s} {t['value']:10.3f}  {t['target']:<10s} {'met' if t['met'] else 'MISSED'}")
    return "\n".join(lines)


def cmd_bench(args) -> int:
    say = (lambda text: None) if args.quiet else (
        lambda text: print(f"pmrac-mav bench: {text}", file=sys.stderr, flush=True))
    res = run_bench(reps=args.reps, calls=args.calls, scenario=args.scenario,
                    mavlink=not args.no_mavlink, rotorpy=not args.no_rotorpy, say=say,
                    dds=False if (args.no_dds or args.no_mavlink) else None, campaign=args.campaign)
    print(json.dumps(res) if args.json else format_table(res))
    return 0


def add_subcommand(sub) -> None:
    b = sub.add_parser("bench", help="performance benchmark on this machine (table, or --json)")
    b.add_argument("--json", action="store_true", help="print one JSON object")
    b.add_argument("--reps", type=int, default=DEFAULT_REPS, help=f"closed-loop repetitions (default {DEFAULT_REPS})")
    b.add_argument("--calls", type=int, default=DEFAULT_CALLS,
                   help=f"individually timed calls per step benchmark (default {DEFAULT_CALLS})")
    b.add_argument("--scenario", default=DEFAULT_SCENARIO, help=f"closed-loop scenario (default {DEFAULT_SCENARIO})")
    b.add_argument("--no-mavlink", action="store_true", help="skip the multi-process MAVLink benchmark (and the DDS one)")
    b.add_argument("--no-rotorpy", action="store_true", help="skip the RotorPy comparison")
    b.add_argument("--no-dds", action="store_true", help="skip the multi-process uXRCE-DDS benchmark")
    b.add_argument("--campaign", action="store_true", help="also benchmark the campaign machinery (local pool and "
                   "Dask, one round of 20 draws; 'pmrac-mav campaign --bench' has more)")
    b.add_argument("-q", "--quiet", action="store_true", help="no progress lines on stderr")
    b.set_defaults(func=cmd_bench)
