"""Flying a campaign: chunks of flights on a local process pool or a Dask cluster.

A *flight* is one (draw, controller).  Flights are grouped into chunks (all
controllers of consecutive draws together, in order) of decreasing size
(guided self-scheduling, :func:`plan_chunks`): the first chunks are about
:data:`CHUNK_TARGET_S` seconds of compute, so that the cost of scheduling a
chunk (pickling, a round trip to the worker, writing its Parquet file) is a
small fraction of it, and each later chunk is a share of what is left, down
to one flight at the end, so that the workers finish together.  Each worker
process prepares itself once — it loads (or, after a source change,
compiles) the compiled kernels by flying every controller for a few
milliseconds — and then flies its chunks with the in-process runner
(:func:`pmrac_mav.sim.runner.simulate`), one row per flight: the draw's
parameters and every ``pmrac-mav sim --json`` key.

Persistence does not wait for the chunk: the worker sends each row the moment
its flight ends (the local pool: a queue to the coordinating process; Dask: a
worker event to the client's subscription), and the coordinator appends it to
the campaign's journal at once (:class:`pmrac_mav.campaign.store.Journal`);
the finished chunk then becomes a Parquet file.  A kill at any instant loses
only the flights being flown; ``resume`` flies only what is missing.
"""

from __future__ import annotations

import math
import os
import signal
import socket
import sys
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

from .spec import CampaignSpec, draw, flight_scenario
from . import store

CHUNK_TARGET_S = 2.0          # compute of the largest chunks
GUIDED_SHARE = 2              # a chunk is 1/(GUIDED_SHARE x workers) of the flights left
STEPS_PER_S_ESTIMATE = 8.0e5  # physics steps per second of one flight, for sizing chunks only
IN_FLIGHT_PER_WORKER = 2      # chunks queued per worker (hides the round trip)
READY_TIMEOUT_S = 900.0       # a worker's first start may compile the kernels (slow on a loaded machine)
DRAIN_TIMEOUT_S = 60.0        # Ctrl-C: longest wait for the chunks in flight
WARM_S = 0.01                 # flight length of the per-worker warm-up

_READY: set[str] = set()      # identities of the specs this process is ready for
_SINK = None                  # local pool worker: the queue rows are streamed on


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


def _pool_init(spec: CampaignSpec, ready, sink=None) -> None:
    global _SINK
    _SINK = sink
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

    t0, c0 = time.perf_counter(), time.thread_time()
    values = draw(spec, n) if values is None else values
    row = {"campaign": spec.name, "identity": spec.identity, "draw": n, "controller": controller}
    row.update({k: v for k, v in values.items()})
    try:
        sc = flight_scenario(spec, values)
        res = simulate(sc, controller, spec.controller_config)
        j = result_json(res)
        j.pop("controller", None)
        row.update(j)
        row["kernel_cpu_s"] = res.kernel_cpu_s
        row["error"] = None
    except Exception as exc:  # a flight that cannot be flown is a row with its reason, not a dead campaign
        row["error"] = f"{type(exc).__name__}: {exc}"[:500]
    row["flight_s"] = time.perf_counter() - t0
    row["flight_cpu_s"] = time.thread_time() - c0
    row["finished_unix_s"] = time.time()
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


def _emit(stream: str, row: dict) -> None:
    """Send one finished row to the coordinator now (local pool: the queue; Dask: a worker event)."""
    if _SINK is not None:
        _SINK.put((stream, row))
        return
    try:
        from distributed import get_worker

        get_worker().log_event(stream, row)
    except (ImportError, ValueError):  # not in a Dask worker: the chunk's result carries the row
        pass


def run_chunk(spec: CampaignSpec, tasks: list[tuple[int, str]],
              stream: str | None = None) -> tuple[list[dict], float, str]:
    """Fly a chunk: (rows, seconds of compute, worker name); with ``stream``, each row is also sent on at once."""
    prepare_worker(spec)
    t0 = time.perf_counter()
    worker = f"{socket.gethostname()}:{os.getpid()}"
    rows = []
    cache: dict[int, dict] = {}
    for n, ctrl in tasks:
        if n not in cache:
            cache = {n: draw(spec, n)}
        row = fly(spec, n, ctrl, dict(cache[n]))
        row["worker"] = worker
        rows.append(row)
        if stream is not None:
            _emit(stream, row)
    return rows, time.perf_counter() - t0, worker


# --------------------------------------------------------------------------- planning
def plan_chunks(spec: CampaignSpec, todo: list[tuple[int, str]], workers: int,
                chunk_flights: int | None = None) -> list[list[tuple[int, str]]]:
    """Group the flights to do into chunks, in order (a fixed size if given, else guided self-scheduling).

    Guided self-scheduling (Polychronopoulos & Kuck, 1987): each chunk takes
    ``1 / (GUIDED_SHARE x workers)`` of the flights still unplanned, at most
    :data:`CHUNK_TARGET_S` of estimated compute, at least one flight.  Chunks
    are handed out in this order to whichever worker is free, so the big ones
    go first and the last ones are single flights: the workers finish within
    about one flight of each other, whatever the flights' lengths (a crash
    ends a flight early).
    """
    if not todo:
        return []
    size = chunk_flights or spec.chunk_flights
    if size:
        return [todo[i:i + size] for i in range(0, len(todo), size)]
    workers = max(1, workers)
    est = spec.duration_s * spec.base.physics_rate_hz / STEPS_PER_S_ESTIMATE
    biggest = max(1, math.ceil(CHUNK_TARGET_S / max(est, 1e-6)))
    chunks, i = [], 0
    while i < len(todo):
        n = min(biggest, max(1, math.ceil((len(todo) - i) / (GUIDED_SHARE * workers))))
        chunks.append(todo[i:i + n])
        i += n
    return chunks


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
        self._sink = ctx.Queue()
        self._handlers: dict = {}
        self._reader = threading.Thread(target=self._read_sink, name="campaign-rows", daemon=True)
        self._reader.start()
        self.pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_pool_init,
                                        initargs=(spec, ready, self._sink))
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

    def _read_sink(self) -> None:
        while True:
            try:
                item = self._sink.get()
            except (EOFError, OSError):
                return
            if item is None:
                return
            stream, row = item
            handler = self._handlers.get(stream)
            if handler is not None:
                try:
                    handler(row)
                except Exception as exc:  # a row that cannot be journaled still arrives with its chunk
                    print(f"pmrac-mav: warning: streamed row not journaled ({type(exc).__name__}: {exc})",
                          file=sys.stderr)

    def subscribe(self, stream: str, handler) -> None:
        """Call ``handler(row)`` for every row streamed on ``stream`` (from the reader thread)."""
        self._handlers[stream] = handler

    def unsubscribe(self, stream: str) -> None:
        self._handlers.pop(stream, None)

    def submit(self, tasks, stream=None):
        return self.pool.submit(run_chunk, self.spec, tasks, stream)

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
        try:
            self._sink.put(None)
        except (OSError, ValueError):
            pass
        self._reader.join(timeout=5.0)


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

    def subscribe(self, stream: str, handler) -> None:
        """Call ``handler(row)`` for every row the workers log as event ``stream`` (client's event loop)."""
        self.client.subscribe_topic(stream, lambda event: handler(event[1]))

    def unsubscribe(self, stream: str) -> None:
        try:
            self.client.unsubscribe_topic(stream)
        except (KeyError, ValueError):
            pass

    def submit(self, tasks, stream=None):
        return self.client.submit(run_chunk, self.spec_future, tasks, stream, pure=False)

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
    compute_s: float = 0.0        # seconds the workers spent flying (sum of the flights' flight_s)
    compute_cpu_s: float = 0.0    # CPU seconds of those flights (their threads' CPU time)
    chunk_s: float = 0.0          # seconds the workers spent in chunks (the flights + sending rows)
    chunk_s_max: float = 0.0      # the longest chunk (what a kill could lose without the journal)
    flight_loop_s: float = 0.0
    workers: int = 0
    backend: str = ""
    files: list = field(default_factory=list)
    worker_names: set = field(default_factory=set)
    streamed: int = 0             # rows journaled from the stream (the rest: from their chunk's result)
    persist_latency_s: list = field(default_factory=list)   # flight end in the worker -> its journal line
    t_start_unix: float = 0.0
    t_end_unix: float = 0.0
    _timeline: dict = field(default_factory=dict)  # worker -> [first flight start, last flight end, gaps s]

    def add_flights(self, worker: str, rows: list) -> None:
        """Account a finished chunk's flights on its worker's timeline (a worker flies one chunk at a time)."""
        tl = self._timeline.setdefault(worker, [math.inf, None, 0.0])
        for r in rows:
            end, dur = r.get("finished_unix_s"), r.get("flight_s")
            if end is None or dur is None:
                continue
            start = end - dur
            tl[0] = min(tl[0], start)
            if tl[1] is not None and start > tl[1]:
                tl[2] += start - tl[1]
            tl[1] = end if tl[1] is None else max(tl[1], end)

    def idle_breakdown(self) -> dict | None:
        """Where the workers' time that was not flying went, as shares of workers x wall: before their first
        flight (``lead_in``), between flights (``between``: round trips, a chunk's set-up and its rows), after
        their last flight (``tail``: waiting for the others), and ``unused`` (worker slots that flew nothing).
        From the wall clocks of the workers and this process: exact on one machine."""
        span = self.t_end_unix - self.t_start_unix
        if span <= 0 or not self.workers:
            return None
        tls = [t for t in self._timeline.values() if t[1] is not None]
        total = self.workers * span
        return {"lead_in": sum(max(0.0, t[0] - self.t_start_unix) for t in tls) / total,
                "between": sum(t[2] for t in tls) / total,
                "tail": sum(max(0.0, self.t_end_unix - t[1]) for t in tls) / total,
                "unused": max(0, self.workers - len(tls)) * span / total}

    @property
    def scheduling_share(self) -> float | None:
        """1 - (flight compute in the workers) / (workers x wall): what scheduling, I/O and idling cost."""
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
        quiet: bool = False, already: int = 0, stream: bool = True) -> RunStats:
    """Fly ``todo`` on ``backend``: each flight journaled when it ends (``stream``), each chunk a Parquet file."""
    chunks = plan_chunks(spec, todo, backend.workers, chunk_flights)
    st = RunStats(flights_total=already + len(todo), flights_before=already, workers=backend.workers,
                  backend=backend.description)
    bar = _progress(st.flights_total, already, quiet)
    window = max(2, IN_FLIGHT_PER_WORKER * backend.workers)
    journal = store.Journal(out)
    topic = f"pmrac-campaign-{uuid.uuid4().hex}" if stream else None
    if topic is not None:
        backend.subscribe(topic, journal.append)
    t0 = time.perf_counter()
    st.t_start_unix = time.time()
    pending = {}
    nxt = 0
    def save(fut):
        rows, chunk_s, worker = backend.result(fut)
        for r in rows:                   # rows whose streamed copy has not arrived (yet): from the result
            journal.append(r, streamed=False)
        st.files.append(store.write_chunk(out, rows))
        journal.sync()
        st.chunks += 1
        st.chunk_s += chunk_s
        st.chunk_s_max = max(st.chunk_s_max, chunk_s)
        st.compute_s += sum(r.get("flight_s") or 0.0 for r in rows)
        st.compute_cpu_s += sum(r.get("flight_cpu_s") or 0.0 for r in rows)
        st.worker_names.add(worker)
        st.add_flights(worker, rows)
        st.flights_done += len(rows)
        st.errors += sum(1 for r in rows if r.get("error") is not None)
        st.flight_loop_s += sum(r.get("wall_s") or 0.0 for r in rows)
        if bar is not None:
            bar.update(len(rows))
            if st.errors:
                bar.set_postfix(errors=st.errors, refresh=False)

    finished = False
    try:
        while nxt < len(chunks) or pending:
            while nxt < len(chunks) and len(pending) < window:
                pending[backend.submit(chunks[nxt], topic)] = nxt
                nxt += 1
            for fut in backend.wait(pending):
                pending.pop(fut)
                save(fut)
        finished = True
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
        if topic is not None:
            backend.unsubscribe(topic)
        journal.close()
        st.streamed = len(journal.latency_s)
        st.persist_latency_s = journal.latency_s
        try:
            if finished:
                journal.remove()              # every row it holds is in the Parquet dataset now
            else:
                store.compact_journals(out)   # interrupted: the journal's extra rows become a Parquet file
        except OSError as exc:  # the next run compacts it instead
            print(f"pmrac-mav: warning: journal {journal.path} left in place ({exc})", file=sys.stderr)
        st.wall_s = time.perf_counter() - t0
        st.t_end_unix = time.time()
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
    store.compact_journals(out)       # the flights a killed run journaled after its last Parquet file
    done = store.done_flights(out) if m is not None else set()
    todo = missing_flights(spec, done)
    return todo, spec.n_flights - len(todo)

