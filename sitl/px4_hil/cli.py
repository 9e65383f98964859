"""``pmrac-mav px4sim``: the plant as PX4's external simulator (and, with ``--with-px4``, PX4 too).

Exit status: 0 done; 1 a link or process failure (PX4 not found, port in
use, PX4 not connecting / not answering, malformed stream); 2 bad input
(files, option values). Errors are one line on stderr; every process this
command started is ended by its PID before it returns.
"""

from __future__ import annotations

import json
import signal
import sys
from pathlib import Path

from .defaults import DEFAULT_INJECT_URL, DEFAULT_PORT, ESTIMATOR_SOURCES

EXIT_OK, EXIT_FAIL, EXIT_USAGE = 0, 1, 2
BUNDLED_VEHICLE = "px4_sih_quadx.toml"


def _err(text: str, code: int) -> int:
    print(f"pmrac-mav px4sim: error: {text}", file=sys.stderr, flush=True)
    return code


def _check_out(path, what: str) -> None:
    """An output file must be creatable before anything starts (bad input: exit 2)."""
    if path is None:
        return
    import os

    d = Path(path).expanduser().resolve().parent
    if not d.is_dir():
        raise ValueError(f"{what} {path}: directory {d} does not exist")
    if not os.access(d, os.W_OK) or (Path(path).exists() and not os.access(path, os.W_OK)):
        raise ValueError(f"{what} {path}: not writable")


def _load(args):
    from pmrac_mav.config.scenario import load_scenario
    from pmrac_mav.config.vehicle import load_vehicle

    from .airframe import read_airframe, rotor_map
    from .sensors import HilNoise

    _check_out(args.log, "--log")
    _check_out(args.px4_log, "--px4-log")
    sc = load_scenario(args.scenario)
    veh = load_vehicle(args.vehicle) if args.vehicle else sc.vehicle
    rmap = None
    if args.airframe:
        try:
            rmap = rotor_map(veh, read_airframe(args.airframe))
        except OSError as exc:
            raise ValueError(f"{args.airframe}: {exc.strerror or exc}") from None
    noise = HilNoise.perfect() if args.perfect_sensors else HilNoise()
    if args.gps_rate is not None:
        if not 2.0 <= args.gps_rate <= 50.0 or abs(250.0 / args.gps_rate - round(250.0 / args.gps_rate)) > 1e-9:
            raise ValueError(f"--gps-rate must divide 250 Hz and lie in [2, 50] Hz (e.g. 5 or 10), got {args.gps_rate:g}")
        from dataclasses import replace

        noise = replace(noise, gps_every=int(round(250.0 / args.gps_rate)))
    if args.gps_drift is not None:
        from dataclasses import replace

        h, v = args.gps_drift
        noise = replace(noise, gps_h_drift_m=h, gps_v_drift_m=v)   # HilNoise checks the values
    if args.seed is not None and args.seed < 0:
        raise ValueError(f"--seed must be >= 0, got {args.seed}")
    return sc, veh, rmap, noise


def cmd_px4sim(args) -> int:
    from pmrac_mav.config.schema import ConfigError

    from .simulator import HilError

    say = (lambda text: None) if args.quiet else (lambda text: print(f"px4sim: {text}", file=sys.stderr, flush=True))
    prev = signal.getsignal(signal.SIGTERM)

    def on_term(signum, frame):
        raise KeyboardInterrupt

    try:
        signal.signal(signal.SIGTERM, on_term)
    except ValueError:   # not the main thread (embedded use)
        prev = None
    try:
        if args.print_airframe:
            from pmrac_mav.config.vehicle import load_vehicle

            from .airframe import airframe_text, estimator_params, px4_env

            if args.vehicle:
                veh = load_vehicle(args.vehicle)
            elif args.scenario:
                veh = _load(args)[1]
            else:
                import pmrac_mav

                veh = load_vehicle(Path(pmrac_mav.__file__).resolve().parent / "data" / "vehicles" / BUNDLED_VEHICLE)
            extra = estimator_params(args.estimator)
            if args.print_airframe == "env":
                for k, v in px4_env(veh, extra).items():
                    print(f"{k}={v}")
            else:
                sys.stdout.write(airframe_text(veh, extra))
            return EXIT_OK
        if not args.scenario:
            return _err("--scenario FILE is required", EXIT_USAGE)
        speed = None if args.free else args.speed
        if args.with_px4:
            return _with_px4(args, speed, say)
        return _serve(args, speed, say)
    except (ConfigError, ValueError) as exc:
        return _err(str(exc), EXIT_USAGE)
    except HilError as exc:
        return _err(str(exc), EXIT_FAIL)
    except OSError as exc:
        return _err(exc.strerror and f"{getattr(exc, 'filename', '') or ''}: {exc.strerror}".lstrip(": ")
                    or str(exc), EXIT_FAIL)
    except KeyboardInterrupt:
        print("pmrac-mav px4sim: interrupted", file=sys.stderr, flush=True)
        return 130
    finally:
        if prev is not None:
            signal.signal(signal.SIGTERM, prev)


def _serve(args, speed, say) -> int:
    from .airframe import VISION_EVERY
    from .simulator import HilOptions, from_scenario

    sc, veh, rmap, noise = _load(args)
    delay = args.timeline_delay if args.timeline_delay is not None else 0.0
    opt = HilOptions(port=args.px4_port, speed=speed, duration_s=args.duration or 0.0, log_path=args.log,
                     inject_url=None if args.no_inject else args.inject_url, timeline_start=args.timeline_start,
                     timeline_delay_s=delay, connect_timeout_s=args.connect_timeout,
                     answer_timeout_s=args.answer_timeout, first_answer_timeout_s=args.first_answer_timeout,
                     vision_every=VISION_EVERY if args.estimator == "vision" else 0)
    sim = from_scenario(sc, vehicle=veh, seed=args.seed, noise=noise, rotor_map=rmap, options=opt, log=say)
    port = sim.listen()
    say(f"listening on 127.0.0.1:{port} for PX4 (vehicle {veh.name}, rotor map PX4->vehicle "
        f"{[i + 1 for i in sim.rotor_map]}, {'free-running' if speed is None else f'{speed:g}x real time'})"
        + (f"; injection port {opt.inject_url}" if opt.inject_url else ""))
    try:
        sim.run()
    finally:
        summary = sim.summary()
        if args.json:
            print(json.dumps(summary), flush=True)
        else:
            say(_format(summary))
    return EXIT_OK


def _with_px4(args, speed, say) -> int:
    from .flight import fly_px4

    sc, veh, rmap, noise = _load(args)
    if args.duration is not None and not args.duration > 0.0:
        raise ValueError(f"--duration must be > 0 s, got {args.duration:g}")
    if rmap is not None and tuple(rmap) != tuple(range(veh.n_rotors)):
        raise ValueError("--with-px4 generates the airframe from the vehicle; --airframe is for an external PX4")
    res = fly_px4(sc, vehicle=veh, speed=speed, hover_s=args.duration, noise=noise, seed=args.seed,
                  log_path=args.log, px4_log_path=args.px4_log, px4_workdir=args.px4_workdir,
                  inject_url=None if args.no_inject else args.inject_url,
                  timeline_delay_s=args.timeline_delay, connect_timeout_s=args.connect_timeout,
                  estimator=args.estimator, say=say)
    if args.json:
        print(json.dumps(res, default=str), flush=True)
    else:
        s = res["simulator"]
        rows = [
            ("scenario", res["scenario"]),
            ("PX4", f"{res['px4_build']} (instance {res['px4_instance']})"),
            ("armed / take-off at", f"{res['armed_at_s']} s / {res['takeoff_at_s']} s (to {res['takeoff_alt_m']:g} m)"),
            ("hover error peak / RMS", f"{res['hover_err_peak_m']} m / {res['hover_err_rms_m']} m over "
                                       f"{res['hover_window_s']} s (truth vs take-off point)"),
            ("  horizontal / vertical peak", f"{res['hover_err_horiz_peak_m']} m / {res['hover_err_vert_peak_m']} m"),
            ("EKF2 vs truth", json.dumps(res["ekf_vs_truth"])),
            ("EKF2 test ratios", json.dumps(res["ekf2_estimator_status"])),
            *[(f"  after {e['type']} at scenario t={e['t_s']:g} s", f"peak {e['peak_m']} m, RMS {e['rms_m']} m")
              for e in res.get("event_peaks", [])],
            ("lockstep real-time factor", f"{s['lockstep_realtime_factor']} ({s['lockstep_s']} s simulated)"),
            ("crashed", f"{s['crashed']}" + (f" ({s['crash_reason']})" if s["crashed"] else "")),
        ]
        w = max(len(k) for k, _ in rows)
        print("\n".join(f"{k:<{w}}  {v}" for k, v in rows), flush=True)
    return EXIT_OK


def _format(s: dict) -> str:
    rtf = s["lockstep_realtime_factor"]
    return (f"done: {s['simulated_s']:.2f} s simulated in {s['wall_s']:.2f} s wall; {s['samples']} samples, "
            f"{s['answers']} answers ({s['unanswered_boot_samples']} unanswered while PX4 booted); lockstep "
            f"{'-' if rtf is None else f'{rtf:.2f}x'} real time; malformed frames {s['malformed_frames']}, "
            f"non-finite controls {s['nonfinite_controls']}, clamped {s['clamped_controls']}; "
            f"crashed: {s['crashed']}")


def add_subcommand(subparsers) -> None:
    p = subparsers.add_parser(
        "px4sim", help="the plant as PX4's external simulator (HIL_SENSOR/HIL_GPS over TCP 4560, lockstep)",
        description="Serve PX4 SITL's simulator_mavlink (PX4 connects as a TCP client): the project's plant, "
                    "faults, wind and scenario timeline, in lockstep with PX4. Start PX4 with "
                    "PX4_SIM_MODEL=none_iris and the vehicle's PX4_PARAM_* (see --print-airframe), or use "
                    "--with-px4 to start PX4 from PX4_SITL_DIR and fly a hover with PX4's own controllers.")
    p.add_argument("--scenario", metavar="FILE", help="scenario TOML: vehicle, seed, physics rate, timeline, start")
    p.add_argument("--vehicle", metavar="FILE", help="vehicle TOML (default: the scenario's)")
    p.add_argument("--px4-port", type=int, default=DEFAULT_PORT, metavar="PORT",
                   help=f"TCP port PX4 connects to (default {DEFAULT_PORT} = PX4 instance 0; 4560 + N for -i N)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--speed", type=float, default=1.0, metavar="X", help="hold X times real time (default 1)")
    g.add_argument("--free", action="store_true", help="free-running: as fast as PX4 answers")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S s of simulated time (default: until "
                   "PX4 disconnects); with --with-px4: hover time after take-off (default: scenario duration)")
    p.add_argument("--log", metavar="FILE", help="truth log CSV of the plant (50 Hz of simulated time)")
    p.add_argument("--seed", type=int, help="RNG seed (sensor noise, turbulence); default: the scenario's")
    p.add_argument("--perfect-sensors", action="store_true", help="no sensor noise (IMU, mag, baro, GPS)")
    p.add_argument("--gps-drift", type=float, nargs=2, metavar=("H", "V"),
                   help="1-sigma of the GPS's slowly wandering error, horizontal per axis and vertical (m; "
                        "default 0.25 0.4, Gauss-Markov with 30 s correlation time; 0 0: white noise only)")
    p.add_argument("--gps-rate", type=float, metavar="HZ", help="HIL_GPS rate (default 10; 250/HZ must be whole)")
    p.add_argument("--estimator", choices=ESTIMATOR_SOURCES, default="gps",
                   help="what PX4's EKF2 fuses for position: gps (PX4's defaults), gps-matched (EKF2's GPS/baro "
                        "noise floors set to the plant's), vision (the plant also sends ODOMETRY position fixes "
                        "at 50 Hz, a motion-capture set-up; GPS fusion off). --print-airframe and --with-px4 "
                        "add the EKF2 parameters; a hand-started PX4 needs them too")
    p.add_argument("--airframe", metavar="FILE", help="PX4 airframe file PX4 runs with: the rotor map PX4 output "
                   "-> vehicle rotor is read from its CA_ROTORn_PX/PY/KM (default: the vehicle's own order)")
    p.add_argument("--inject-url", default=DEFAULT_INJECT_URL, metavar="URL",
                   help=f"the plant's injection port (SIM_* parameters, INJECT_FAILURE; default {DEFAULT_INJECT_URL}; "
                        "pmrac-mav inject --connect udpin:0.0.0.0:14570 ...)")
    p.add_argument("--no-inject", action="store_true", help="no injection port")
    p.add_argument("--timeline-start", choices=("arm", "boot"), default="arm",
                   help="scenario t = 0 at PX4's first arming (default) or at simulator t = 0")
    p.add_argument("--timeline-delay", type=float, metavar="S",
                   help="extra delay of the scenario timeline (default 0; --with-px4: 10 s for scenarios that "
                        "start in hover, the climb and settling)")
    p.add_argument("--connect-timeout", type=float, default=60.0, metavar="S",
                   help="wait this long for PX4 to connect (default 60)")
    p.add_argument("--first-answer-timeout", type=float, default=120.0, metavar="S",
                   help="after connecting, wait this long for PX4's first HIL_ACTUATOR_CONTROLS (default 120)")
    p.add_argument("--answer-timeout", type=float, default=10.0, metavar="S",
                   help="in lockstep, PX4 silent this long (wall) is an error (default 10)")
    p.add_argument("--with-px4", action="store_true",
                   help="also start PX4 SITL from PX4_SITL_DIR (free instance), arm, take off to the scenario's "
                        "hover altitude and hold it with PX4's own controllers; prints hover error and EKF2 status")
    p.add_argument("--px4-log", metavar="FILE", help="--with-px4: keep PX4's console output here")
    p.add_argument("--px4-workdir", metavar="DIR", help="--with-px4: keep PX4's work directory here (rootfs with "
                   "its parameters and the flight's ULog under rootfs/log/; default: a temporary one, removed)")
    p.add_argument("--print-airframe", choices=("env", "file"),
                   help="print the vehicle's PX4 parameters as PX4_PARAM_* lines (env) or an airframe file; exit")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.add_argument("--quiet", action="store_true", help="no status lines on stderr")
    p.set_defaults(func=cmd_px4sim)
