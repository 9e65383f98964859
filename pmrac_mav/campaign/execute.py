"""Flying a campaign: chunks of flights on a local process pool or a Dask cluster.

A *flight* is one (draw, controller).  Flights are grouped into chunks (all
controllers of consecutive draws together) sized so that one chunk is about
:data:`CHUNK_TARGET_S` seconds of compute: the cost of scheduling a chunk
(pickling, a round trip to the worker, writing its Parquet file) is then a
small fraction of it.  Each worker process prepares itself once — it loads
(or, after a source change, compiles) the compiled kernels by flying every
controller for a few milliseconds — and then flies its chunks with the
in-process runner (:func:`pmrac_mav.sim.runner.simulate`) and returns one row
per flight: the draw's parameters and every ``pmrac-mav sim --json`` key.

The coordinating process writes each finished chunk at once
(:func:`pmrac_mav.campaign.store.write_chunk`), so a kill at any instant
loses only the chunks in flight; ``resume`` flies only what is missing.
"""

from __future__ import annotations

import math
import os
import signal
import socket
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from .spec import CampaignSpec, draw, flight_scenario
from . import store

CHUNK_TARGET_S = 2.0          # compute per chunk
CHUNKS_PER_WORKER_MIN = 8     # at least this many chunks per worker (load balance at the end)
STEPS_PER_S_ESTIMATE = 8.0e5  # physics steps per second of one flight, for sizing chunks only
IN_FLIGHT_PER_WORKER = 2      # chunks queued per worker (hides the round trip)
READY_TIMEOUT_S = 900.0       # a worker's first start may compile the kernels (slow on a loaded machine)
DRAIN_TIMEOUT_S = 60.0        # Ctrl-C: longest wait for the chunks in flight
WARM_S = 0.01                 # flight length of the per-worker warm-up

_READY: set[str] = set()      # identities of the specs this process is ready for


# --------------------------------------------------------------------------- worker side
def _die_with_parent() -> None:
    """Linux: a worker of the local pool dies with the campaign process (SIGKILL included)."""
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass


def prepare_worker(spec: CampaignSpec) -> float:
    """Load the compiled kernels once per process (a few ms of flight per controller); returns seconds."""
    if spec.identity in _READY:
        return 0.0
    from ..sim.runner import simulate

    t0 = time.perf_counter()
    for arch in spec.controllers:
        try:
            simulate(flight_scenario(spec, draw(spec, 0)), arch, spec.controller_config, duration_s=WARM_S)
        except Exception:  # a draw that cannot be flown is reported in its own row, not here
            pass
    _READY.add(spec.identity)
    return time.perf_counter() - t0


def _pool_init(spec: CampaignSpec, ready) -> None:
    _die_with_parent()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the coordinator handles Ctrl-C
    try:
        prepare_worker(spec)
    finally:
        if ready is not None:
            ready.put(os.getpid())


def fly(spec: CampaignSpec, n: int, controller: str, values: dict | None = None) -> dict:
    """Fly draw ``n`` with ``controller``; the campaign's row (never raises for a flight's own failure)."""
    from ..sim.runner import result_json, simulate

    t0 = time.perf_counter()
    values = draw(spec, n) if values is None else values
    row = {"campaign": spec.name, "identity": spec.identity, "draw": n, "controller": controller}
    row.update({k: v for k, v in values.items()})
    try:
        sc = flight_scenario(spec, values)
        res = simulate(sc, controller, spec.controller_config)
        j = result_json(res)
        j.pop("controller", None)
        row.update(j)
        row["error"] = None
    except Exception as exc:  # a flight that cannot be flown is a row with its reason, not a dead campaign
        row["error"] = f"{type(exc).__name__}: {exc}"[:500]
    row["flight_s"] = time.perf_counter() - t0
    if row.get("error") is None:
        row["success"] = _success(spec, row)
        row["overhead_s"] = row["flight_s"] - row["wall_s"]
    return row


def _success(spec: CampaignSpec, row: dict) -> bool:
    if row.get("crashed"):
        return False
    v = row.get(spec.success.metric)
    if v is None:
        v = row.get("pos_err_peak_m")
    return v is not None and v <= spec.success.max_peak_m


def run_chunk(spec: CampaignSpec, tasks: list[tuple[int, str]]) -> tuple[list[dict], float, str]:
    """Fly a chunk: (rows, seconds of compute, worker name)."""
    prepare_worker(spec)
    t0 = time.perf_counter()
    rows = []
    cache: dict[int, dict] = {}
    for n, ctrl in tasks:
        if n not in cache:
            cache = {n: draw(spec, n)}
        rows.append(fly(spec, n, ctrl, dict(cache[n])))
    worker = f"{socket.gethostname()}:{os.getpid()}"
    for r in rows:
        r["worker"] = worker
    return rows, time.perf_counter() - t0, worker


# --------------------------------------------------------------------------- planning
def plan_chunks(spec: CampaignSpec, todo: list[tuple[int, str]], workers: int,
                chunk_flights: int | None = None) -> list[list[tuple[int, str]]]:
    """Group the flights to do into chunks (keeps a draw's controllers together when it can)."""
    if not todo:
        return []
    size = chunk_flights or spec.chunk_flights
    if size:
        return [todo[i:i + size] for i in range(0, len(todo), size)]
    workers = max(1, workers)
    est = spec.duration_s * spec.base.physics_rate_hz / STEPS_PER_S_ESTIMATE
    size = max(1, math.ceil(CHUNK_TARGET_S / max(est, 1e-6)))
    size = min(size, max(1, math.ceil(len(todo) / (CHUNKS_PER_WORKER_MIN * workers))))
    # a whole number of chunks per worker, of nearly equal sizes: no worker is left with one more at the end
    n = math.ceil(len(todo) / size)
    n = min(len(todo), math.ceil(n / workers) * workers)
    bounds = [round(i * len(todo) / n) for i in range(n + 1)]
    return [todo[bounds[i]:bounds[i + 1]] for i in range(n)]


def missing_flights(spec: CampaignSpec, done: set) -> list[tuple[int, str]]:
    return [(n, c) for n in range(spec.n_draws) for c in spec.controllers if (n, c) not in done]


# --------------------------------------------------------------------------- backends
class LocalBackend:
    """A process pool over this machine's cores (spawned processes, one per worker)."""

    def __init__(self, spec: CampaignSpec, workers: int, wait_ready: bool = True):
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        t0 = time.perf_counter()
        ctx = mp.get_context("spawn")
        ready = ctx.Queue() if wait_ready else None
        self.workers = workers
        self.pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_pool_init,
                                        initargs=(spec, ready))
        self.spec = spec
        self.description = f"local pool, {workers} worker process{'es' if workers > 1 else ''}"
        if wait_ready:
            # start every worker now and wait until each has its kernels (excluded from timings)
            import queue

            futs = [self.pool.submit(os.getpid) for _ in range(workers)]
            seen: set[int] = set()
            t_end = time.monotonic() + READY_TIMEOUT_S
            while len(seen) < workers:
                try:
                    seen.add(ready.get(timeout=0.5))
                except queue.Empty:
                    bad = [f for f in futs if f.done() and f.exception() is not None]
                    if bad or time.monotonic() > t_end:
                        self.pool.shutdown(wait=False, cancel_futures=True)
                        why = f"{type(bad[0].exception()).__name__}: {bad[0].exception()}" if bad else \
                            f"not ready within {READY_TIMEOUT_S:g} s"
                        raise RuntimeError(f"the worker processes did not start ({why})") from None
            for f in futs:
                f.result()
        self.startup_s = time.perf_counter() - t0

    def submit(self, tasks):
        return self.pool.submit(run_chunk, self.spec, tasks)

    def wait(self, pending):
        from concurrent.futures import FIRST_COMPLETED, wait

        done, _ = wait(pending, return_when=FIRST_COMPLETED)
        return done

    @staticmethod
    def result(fut):
        return fut.result()

    def drain(self, pending, timeout_s):
        """Cancel the chunks not started yet; the finished ones among the rest (waiting up to timeout_s)."""
        from concurrent.futures import wait

        live = [f for f in pending if not f.cancel()]
        done, _ = wait(live, timeout=timeout_s)
        return [f for f in done if not f.cancelled() and f.exception() is None]

    def close(self, cancel=False):
        self.pool.shutdown(wait=not cancel, cancel_futures=cancel)


class SchedulerUnreachable(Exception):
    """The Dask scheduler could not be reached (exit status 1)."""


class DaskBackend:
    """A Dask ``distributed`` cluster: the spec is broadcast once, chunks are tasks."""

    def __init__(self, spec: CampaignSpec, address: str, timeout_s: float = 10.0, wait_ready: bool = True):
        try:
            from distributed import Client
        except ImportError:
            raise RuntimeError("--scheduler needs the 'distributed' package: "
                               "pip install 'pmrac-mav[campaign]'") from None
        import logging

        logging.getLogger("distributed").setLevel(logging.ERROR)
        t0 = time.perf_counter()
        try:
            self.client = Client(address, timeout=timeout_s)
        except (OSError, TimeoutError) as exc:
            raise SchedulerUnreachable(f"cannot reach the Dask scheduler at {address} "
                                       f"within {timeout_s:g} s ({type(exc).__name__})") from None
        try:
            self.client.wait_for_workers(1, timeout=timeout_s)
        except (OSError, TimeoutError):
            self.client.close()
            raise SchedulerUnreachable(f"the Dask scheduler at {address} has no workers "
                                       f"(waited {timeout_s:g} s)") from None
        self.workers = max(1, sum(self.client.nthreads().values()))
        self.spec = spec
        self.spec_future = self.client.scatter(spec, broadcast=True, hash=False)
        self.description = f"Dask scheduler {address}, {self.workers} worker thread(s)"
        if wait_ready:
            self.client.run(prepare_worker, spec)
        self.startup_s = time.perf_counter() - t0

    def submit(self, tasks):
        return self.client.submit(run_chunk, self.spec_future, tasks, pure=False)

    def wait(self, pending):
        from distributed import wait

        return wait(list(pending), return_when="FIRST_COMPLETED").done

    @staticmethod
    def result(fut):
        return fut.result()

    def drain(self, pending, timeout_s):
        """The chunks in flight that finish within timeout_s (the scheduler cannot tell queued from running)."""
        from distributed import wait

        try:
            wait(list(pending), timeout=timeout_s)
        except TimeoutError:
            pass
        return [f for f in pending if f.status == "finished"]

    def close(self, cancel=False):
        try:
            self.client.close(timeout=5)
        except Exception:  # closing a client whose scheduler died must not mask the real outcome
            pass


# --------------------------------------------------------------------------- the run
@dataclass
class RunStats:
    flights_done: int = 0
    flights_total: int = 0
    flights_before: int = 0
    chunks: int = 0
    errors: int = 0
    wall_s: float = 0.0
    compute_s: float = 0.0
    flight_loop_s: float = 0.0
    workers: int = 0
    backend: str = ""
    files: list = field(default_factory=list)
    worker_names: set = field(default_factory=set)

    @property
    def scheduling_share(self) -> float | None:
        """1 - (compute in the workers) / (workers x wall): what scheduling, I/O and idling cost."""
        if self.wall_s <= 0 or not self.workers:
            return None
        return 1.0 - self.compute_s / (self.workers * self.wall_s)


def _progress(total, initial, quiet):
    if quiet:
        return None
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    return tqdm(total=total, initial=initial, unit="flight", dynamic_ncols=True, smoothing=0.05,
                mininterval=0.5 if sys.stderr.isatty() else 10.0, file=sys.stderr)


def run(spec: CampaignSpec, out: Path, backend, todo: list[tuple[int, str]], *, chunk_flights: int | None = None,
        quiet: bool = False, already: int = 0) -> RunStats:
    """Fly ``todo`` on ``backend``, writing each finished chunk under ``out``; returns the statistics."""
    chunks = plan_chunks(spec, todo, backend.workers, chunk_flights)
    st = RunStats(flights_total=already + len(todo), flights_before=already, workers=backend.workers,
                  backend=backend.description)
    bar = _progress(st.flights_total, already, quiet)
    window = max(2, IN_FLIGHT_PER_WORKER * backend.workers)
    t0 = time.perf_counter()
    pending = {}
    nxt = 0
    def save(fut):
        rows, compute_s, worker = backend.result(fut)
        st.files.append(store.write_chunk(out, rows))
        st.chunks += 1
        st.compute_s += compute_s
        st.worker_names.add(worker)
        st.flights_done += len(rows)
        st.errors += sum(1 for r in rows if r.get("error") is not None)
        st.flight_loop_s += sum(r.get("wall_s") or 0.0 for r in rows)
        if bar is not None:
            bar.update(len(rows))
            if st.errors:
                bar.set_postfix(errors=st.errors, refresh=False)

    try:
        while nxt < len(chunks) or pending:
            while nxt < len(chunks) and len(pending) < window:
                pending[backend.submit(chunks[nxt])] = nxt
                nxt += 1
            for fut in backend.wait(pending):
                pending.pop(fut)
                save(fut)
    except KeyboardInterrupt:
        # Ctrl-C: drop the queued chunks, keep the ones being flown (a second Ctrl-C drops them too)
        try:
            print(f"pmrac-mav: interrupted: saving the chunks in flight (at most {DRAIN_TIMEOUT_S:g} s; "
                  f"Ctrl-C again to drop them)", file=sys.stderr)
            for fut in backend.drain(pending, DRAIN_TIMEOUT_S):
                try:
                    save(fut)
                except Exception:  # a chunk that failed while stopping is simply not saved
                    pass
        except KeyboardInterrupt:
            pass
        backend.close(cancel=True)
        raise
    except BaseException:
        backend.close(cancel=True)
        raise
    finally:
        st.wall_s = time.perf_counter() - t0
        if bar is not None:
            bar.close()
    return st


def default_workers() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def check_out(spec: CampaignSpec, out: Path, resume: bool) -> dict | None:
    """Raise FileExistsError if ``out`` cannot take this campaign; returns its manifest (None if new)."""
    m = store.read_manifest(out)
    if m is not None:
        if not resume:
            raise FileExistsError(f"{out} already holds campaign {m.get('name')!r}: pass --resume to "
                                  f"finish it, or choose another --out")
        if m["identity"] != spec.identity:
            raise FileExistsError(f"{out} holds a different campaign (identity {m['identity']}, this spec "
                                  f"{spec.identity}): the base scenario, seed, parameters or files differ")
    elif out.exists() and any(out.iterdir()) and not (out / store.RESULTS).is_dir():
        raise FileExistsError(f"{out} exists and is not a campaign directory")
    return m


def prepare_out(spec: CampaignSpec, out: Path, resume: bool) -> tuple[list, int]:
    """Check/create the directory; returns (flights to do, flights already done)."""
    m = check_out(spec, out, resume)
    store.write_manifest(out, spec)   # rewritten: the controllers or draws may have grown
    store.clean_temporaries(out)
    done = store.done_flights(out) if m is not None else set()
    todo = missing_flights(spec, done)
    return todo, spec.n_flights - len(todo)

