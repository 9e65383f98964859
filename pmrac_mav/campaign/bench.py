"""``pmrac-mav campaign --bench``: what the campaign machinery costs on this machine.

All figures are measured here, now, on the same flights (the first ``draws``
draws of the spec, every controller):

- **serial**: the flights one after another in this process, no pool, no
  files — the reference compute time ``T1``;
- **per-flight overhead**: per flight, the time outside the runner's timed
  closed loop (drawing the parameters, building the scenario, plant and
  controller, metrics, the row): ``flight_s - wall_s``; median and p95; and
  the time outside the compiled kernel itself, ``flight_s - kernel_s`` (the
  above plus the Python between kernel calls: the event timeline and the
  wind's noise blocks; the sensor noise is drawn inside the kernel);
- **local, 2 workers**: the whole campaign path (guided chunks, a process pool
  of 2, each row streamed to the journal when its flight ends, one Parquet
  file per chunk) — ``T2``; parallel efficiency ``T1 / (2 T2)``;
- **Dask, 2 workers**: the same through a real scheduler and 2 worker
  processes started on 127.0.0.1 — efficiency ``T1 / (2 T_dask)``;
- **scheduling share**: 1 - (the flights' time in the workers) / (workers x
  wall time) of each parallel run; and its CPU-time form, 1 - (the flights'
  CPU time) / (CPU time of every process of the run), which other jobs on
  the machine do not move;
- **persistence**: for each streamed row, the time from the end of its flight
  in the worker to its line in the journal (median, p95, max); what a kill
  would lose per worker (the flight in progress, vs the longest chunk if rows
  were saved per chunk only); with ``tradeoff``, the same flights again with
  rows saved per chunk only (no stream) and with one flight per chunk (each
  flight its own task and Parquet file), for the cost of each way;
- the time the whole spec would take at the measured 2-worker rate
  (``projected``), and with ``--full`` the measured time of the whole spec;
- **CPU-time efficiency**: the CPU time of the serial run divided by the CPU
  time that every process of the parallel run used (coordinator, workers, and
  for Dask the scheduler; read from ``/proc``).  Other processes on the
  machine do not change it, so on a loaded machine it shows what the campaign
  machinery itself costs, where the wall-clock efficiency also shows how much
  of the cores the campaign got.

The three modes run in turn, ``rounds`` times (the pool and the cluster stay
up); each mode's shortest round counts, and every round's figures are kept.
Worker start-up (spawning, loading the compiled kernels) is excluded from the
parallel timings and reported apart.  The load average is recorded: on a
shared machine the parallel figures drop when other processes use the cores.
"""

from __future__ import annotations

import dataclasses
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from . import execute as ex

TARGETS = {"local_efficiency": (0.90, ">="), "dask_efficiency": (0.80, ">="),
           "overhead_median_ms": (10.0, "<="), "outside_kernel_median_ms": (10.0, "<="),
           "outside_kernel_cpu_median_ms": (10.0, "<="),
           "scheduling_share_local": (0.05, "<="),
           "scheduling_share_dask": (0.05, "<="), "full_spec_s": (300.0, "<="),
           "projected_full_s": (300.0, "<=")}


def bundled_spec() -> Path:
    return Path(__file__).resolve().parent.parent / "data" / "campaigns" / "thesis_envelope.toml"


def _load():
    try:
        return os.getloadavg()
    except OSError:  # pragma: no cover
        return (float("nan"),) * 3


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of a live process (Linux /proc; NaN elsewhere)."""
    try:
        f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return float("nan")


def _parallel(spec, backend, todo, label, pids, stream=True, chunk_flights=None):
    """Run ``todo`` on ``backend``; returns (stats, CPU seconds of the processes ``pids`` + this one)."""
    with tempfile.TemporaryDirectory(prefix=f"pmrac-bench-{label}-") as d:
        out = Path(d)
        ex.store.write_manifest(out, spec)
        c0 = {p: _cpu_s(p) for p in pids}
        p0 = time.process_time()
        st = ex.run(spec, out, backend, todo, quiet=True, stream=stream, chunk_flights=chunk_flights)
        cpu = time.process_time() - p0 + sum(_cpu_s(p) - c for p, c in c0.items())
        n_rows = len(ex.store.done_flights(out))
    if n_rows != len(todo):
        raise RuntimeError(f"{label}: {n_rows} rows on disk for {len(todo)} flights")
    return st, cpu


def _ms(a) -> dict | None:
    a = np.asarray(a, dtype=float)
    if not a.size:
        return None
    return {"median": float(1e3 * np.median(a)), "p95": float(1e3 * np.percentile(a, 95)),
            "max": float(1e3 * a.max())}


def _round(st, cpu) -> dict:
    """The figures of one parallel run."""
    return {"wall_s": st.wall_s, "cpu_s": cpu, "chunks": st.chunks, "scheduling_share": st.scheduling_share,
            "scheduling_share_cpu": 1.0 - st.compute_cpu_s / cpu if cpu > 0 else None,
            "largest_chunk_s": st.chunk_s_max, "streamed_rows": st.streamed, "rows": st.flights_done,
            "idle": st.idle_breakdown(),
            "persist_latency_ms": _ms(st.persist_latency_s)}


def run_bench(spec_path=None, draws: int = 40, dask: bool = True, full: bool = False, workers: int = 2,
              rounds: int = 3, tradeoff: bool = False) -> dict:
    """Serial, local and Dask runs of the same flights, ``rounds`` times in turn; the best round counts.

    On a shared machine the CPU the benchmark gets changes from minute to minute; taking the
    shortest time of each mode over interleaved rounds compares the modes at their best moment
    (every round's figures are in the result too).
    """
    import contextlib

    from .spec import load_spec

    full_spec = load_spec(spec_path or bundled_spec())
    spec = dataclasses.replace(full_spec, draws=max(1, min(draws, full_spec.draws)))
    todo = ex.missing_flights(spec, set())
    res: dict = {"machine": {"cpus": ex.default_workers(), "python": platform.python_version(),
                             "loadavg_start": _load()},
                 "spec": str(full_spec.file), "flights": len(todo), "flight_s_simulated": spec.duration_s,
                 "rounds": rounds}
    t = time.perf_counter()
    ex.prepare_worker(spec)
    res["warmup_s"] = time.perf_counter() - t
    runs: dict[str, list] = {"serial": [], "local": [], "dask": []}
    over, outside, outside_cpu = [], [], []
    with contextlib.ExitStack() as stack:
        local = ex.LocalBackend(spec, workers)
        stack.callback(local.close)
        res["local_startup_s"] = local.startup_s
        dask_b = dask_pids = None
        if dask:
            try:
                from .cluster import local_cluster

                addr, dask_pids = stack.enter_context(local_cluster(workers))
                dask_b = ex.DaskBackend(spec, addr, timeout_s=60.0)
                stack.callback(dask_b.close)
                res["dask_startup_s"] = dask_b.startup_s
            except ImportError:
                res["dask"] = {"skipped": "distributed is not installed (pip install 'pmrac-mav[campaign]')"}
        for _ in range(max(1, rounds)):
            t, c = time.perf_counter(), time.process_time()
            rows, _, _ = ex.run_chunk(spec, todo)
            runs["serial"].append({"wall_s": time.perf_counter() - t, "cpu_s": time.process_time() - c,
                                   "loop_s_median": float(np.median([r["wall_s"] for r in rows if r.get("wall_s")]))})
            good = [r for r in rows if r.get("error") is None]
            over += [1e3 * r["overhead_s"] for r in good]
            outside += [1e3 * (r["flight_s"] - r["kernel_s"]) for r in good]
            outside_cpu += [1e3 * (r["flight_cpu_s"] - r["kernel_cpu_s"]) for r in good]
            runs["local"].append(_round(*_parallel(spec, local, todo, "local", list(local.pool._processes))))
            if dask_b is not None:
                runs["dask"].append(_round(*_parallel(spec, dask_b, todo, "dask", dask_pids)))
        if tradeoff:
            # the same flights, persisted per chunk only (no stream), and as one flight per chunk
            res["tradeoff"] = {}
            for name, backend, pids in (("local", local, list(local.pool._processes)), ("dask", dask_b, dask_pids)):
                if backend is None:
                    continue
                res["tradeoff"][name] = {
                    "per_chunk_only": _round(*_parallel(spec, backend, todo, name, pids, stream=False)),
                    "one_flight_per_chunk": _round(*_parallel(spec, backend, todo, name, pids, stream=False,
                                                              chunk_flights=1))}
    flight_s = [r["flight_s"] for r in rows if r.get("error") is None]
    res["flight_ms"] = _ms(flight_s)
    over = np.array(over)
    res["overhead_ms"] = {"median": float(np.median(over)), "p95": float(np.percentile(over, 95)),
                          "max": float(over.max())}
    res["outside_kernel_ms"] = dict(_ms(np.array(outside) / 1e3), flights=len(outside))
    res["outside_kernel_cpu_ms"] = _ms(np.array(outside_cpu) / 1e3)
    best = {k: min(v, key=lambda r: r["wall_s"]) for k, v in runs.items() if v}
    t1, cpu1 = best["serial"]["wall_s"], min(r["cpu_s"] for r in runs["serial"])
    res["serial"] = dict(best["serial"], flights_per_s=len(todo) / t1, rounds=runs["serial"])
    for k in ("local", "dask"):
        if k in best:
            b = best[k]
            res[k] = dict(b, workers=workers, startup_s=res.get(f"{k}_startup_s"),
                          flights_per_s=len(todo) / b["wall_s"], efficiency=t1 / (workers * b["wall_s"]),
                          cpu_efficiency=cpu1 / min(r["cpu_s"] for r in runs[k]),
                          efficiency_per_round=[s_["wall_s"] / (workers * r["wall_s"])
                                                for s_, r in zip(runs["serial"], runs[k])],
                          scheduling_share_per_round=[r["scheduling_share"] for r in runs[k]],
                          scheduling_share_cpu_best=min(r["scheduling_share_cpu"] for r in runs[k]),
                          rounds=runs[k])
    lat = [r["persist_latency_ms"] for k in ("local", "dask") for r in runs[k] if r["persist_latency_ms"]]
    res["persistence"] = {
        "journal_latency_ms": {k: [r["persist_latency_ms"] for r in runs[k]] for k in ("local", "dask") if runs[k]},
        "streamed_rows_frac": {k: sum(r["streamed_rows"] for r in runs[k]) / max(1, sum(r["rows"] for r in runs[k]))
                               for k in ("local", "dask") if runs[k]},
        "at_risk_per_worker_s": {"streamed": res["flight_ms"]["max"] / 1e3,
                                 "per_chunk_only": max(r["largest_chunk_s"] for k in ("local", "dask")
                                                       for r in runs[k])},
        "journal_latency_ms_max": max((x["max"] for x in lat), default=None)}

    res["full_spec_flights"] = full_spec.n_flights
    res["projected_full_s"] = full_spec.n_flights / res["local"]["flights_per_s"]
    if full:
        backend = ex.LocalBackend(full_spec, workers)
        try:
            st, _ = _parallel(full_spec, backend, ex.missing_flights(full_spec, set()), "full", [])
        finally:
            backend.close()
        res["full"] = {"wall_s": st.wall_s, "startup_s": backend.startup_s,
                       "flights_per_s": full_spec.n_flights / st.wall_s, "scheduling_share": st.scheduling_share}
    res["machine"]["loadavg_end"] = _load()
    res["targets"] = _targets(res)
    return res


def _targets(res: dict) -> dict:
    vals = {"local_efficiency": res["local"]["efficiency"], "overhead_median_ms": res["overhead_ms"]["median"],
            "outside_kernel_median_ms": res["outside_kernel_ms"]["median"],
            "outside_kernel_cpu_median_ms": res["outside_kernel_cpu_ms"]["median"],
            "scheduling_share_local": res["local"]["scheduling_share"], "projected_full_s": res["projected_full_s"]}
    d = res.get("dask") or {}
    if "efficiency" in d:
        vals["dask_efficiency"] = d["efficiency"]
        vals["scheduling_share_dask"] = d["scheduling_share"]
    if "full" in res:
        vals["full_spec_s"] = res["full"]["wall_s"]
    out = {}
    for k, v in vals.items():
        bar, op = TARGETS[k]
        out[k] = {"value": v, "target": f"{op} {bar:g}", "met": bool(v <= bar if op == "<=" else v >= bar)}
    return out


def _idle_text(idle: dict | None) -> str:
    if not idle:
        return ""
    return ("; not flying: " + ", ".join(f"{k.replace('_', '-')} {100 * v:.1f} %" for k, v in idle.items()))


def _parallel_line(label: str, r: dict, startup: str) -> str:
    rounds = ", ".join(f"{100 * x:.1f}" for x in r["scheduling_share_per_round"])
    return (f"{label} {r['wall_s']:7.2f} s  {r['flights_per_s']:6.2f} flights/s  efficiency {100 * r['efficiency']:.1f} %"
            f"  scheduling {100 * r['scheduling_share']:.1f} % (rounds {rounds} %; CPU form, best "
            f"{100 * r['scheduling_share_cpu_best']:.1f} %{_idle_text(r.get('idle'))})  ({r['chunks']} chunks; "
            f"{startup} {r['startup_s']:.1f} s, excluded); CPU-time efficiency {100 * r['cpu_efficiency']:.1f} %")


def format_bench(res: dict) -> str:
    m = res["machine"]
    la = " / ".join(f"{x:.2f}" for x in m["loadavg_start"])
    le = " / ".join(f"{x:.2f}" for x in m["loadavg_end"])
    s, lo = res["serial"], res["local"]
    L = [f"machine: {m['cpus']} CPUs, Python {m['python']}; load average (1/5/15 min) {la} at start, {le} at end",
         f"flights: {res['flights']} ({res['flight_s_simulated']:g} s each) from {res['spec']}; best of "
         f"{res['rounds']} interleaved rounds (efficiency per round: local "
         f"{', '.join(f'{100 * e:.0f} %' for e in res['local']['efficiency_per_round'])}"
         + (f"; Dask {', '.join(f'{100 * e:.0f} %' for e in res['dask']['efficiency_per_round'])}"
            if 'efficiency_per_round' in (res.get('dask') or {}) else "") + ")", "",
         f"serial, in this process:      {s['wall_s']:7.2f} s  {s['flights_per_s']:6.2f} flights/s  "
         f"(closed loop median {1e3 * s['loop_s_median']:.1f} ms/flight)",
         f"per-flight overhead outside the compiled loop: median {res['overhead_ms']['median']:.2f} ms, "
         f"p95 {res['overhead_ms']['p95']:.2f} ms, max {res['overhead_ms']['max']:.2f} ms (outside simulate's "
         f"timed loop)",
         f"per-flight time outside the compiled kernel (flight_s - kernel_s): median "
         f"{res['outside_kernel_ms']['median']:.2f} ms, p95 {res['outside_kernel_ms']['p95']:.2f} ms "
         f"({res['outside_kernel_ms']['flights']} flights; a whole flight: median {res['flight_ms']['median']:.1f} ms); "
         f"in CPU time (flight_cpu_s - kernel_cpu_s): median {res['outside_kernel_cpu_ms']['median']:.2f} ms, "
         f"p95 {res['outside_kernel_cpu_ms']['p95']:.2f} ms",
         _parallel_line(f"local pool, {lo['workers']} workers:       ", lo, "start-up")]
    d = res.get("dask") or {}
    if "efficiency" in d:
        L.append(_parallel_line(f"Dask, {d['workers']} workers (loopback): ", d, "cluster ready"))
    elif d:
        L.append(f"Dask: {d.get('skipped')}")
    per = res.get("persistence") or {}
    for k, lats in (per.get("journal_latency_ms") or {}).items():
        lats = [x for x in lats if x]
        if lats:
            L.append(f"persistence, {k}: {100 * per['streamed_rows_frac'][k]:.1f} % of the rows journaled from the "
                     f"stream; flight end -> journal line: median "
                     f"{', '.join('%.1f' % x['median'] for x in lats)} ms, max {max(x['max'] for x in lats):.1f} ms "
                     f"(per round)")
    if per:
        a = per["at_risk_per_worker_s"]
        L.append(f"a kill loses per worker at most the flight in progress ({1e3 * a['streamed']:.0f} ms of compute, "
                 f"longest flight); saved per chunk only it would be the chunk in progress (longest "
                 f"{a['per_chunk_only']:.2f} s)")
    for k, t in (res.get("tradeoff") or {}).items():
        for name, r in t.items():
            L.append(f"trade-off, {k}, {name.replace('_', ' ')}: {r['wall_s']:.2f} s, {r['chunks']} chunks, "
                     f"scheduling {100 * r['scheduling_share']:.1f} % (CPU form {100 * r['scheduling_share_cpu']:.1f} %"
                     f"{_idle_text(r.get('idle'))}), longest chunk {r['largest_chunk_s']:.2f} s")
    L.append(f"whole spec ({res['full_spec_flights']} flights) at the 2-worker rate: {res['projected_full_s']:.0f} s "
             f"(projected)")
    if "full" in res:
        f = res["full"]
        L.append(f"whole spec, measured: {f['wall_s']:.1f} s ({f['flights_per_s']:.1f} flights/s, "
                 f"scheduling {100 * f['scheduling_share']:.1f} %; start-up {f['startup_s']:.1f} s)")
    L += ["", "targets:"]
    for k, t in res["targets"].items():
        L.append(f"  {k:<26s} {t['value']:10.3f}  {t['target']:<8s} {'met' if t['met'] else 'MISSED'}")
    return "\n".join(L)
