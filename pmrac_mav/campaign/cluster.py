"""A real Dask ``distributed`` cluster on loopback: one scheduler and N worker processes.

Used by the campaign benchmark (and the tests) to measure the Dask path on this
machine.  Each process is started with the ``distributed`` command-line entry
points (``python -m distributed.cli.dask_scheduler`` / ``dask_worker``, no
nanny, one thread each, no dashboard), bound to 127.0.0.1, and ended by its PID
(SIGTERM, then SIGKILL after a grace period).
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time

HOST = "127.0.0.1"


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((HOST, 0))
        return s.getsockname()[1]


def _stop(proc: subprocess.Popen, grace_s: float = 5.0) -> None:
    if proc.poll() is not None:
        return
    try:
        os.kill(proc.pid, signal.SIGTERM)
        proc.wait(timeout=grace_s)
    except subprocess.TimeoutExpired:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=grace_s)
    except ProcessLookupError:
        pass


def _wait_port(port: int, proc: subprocess.Popen, timeout_s: float) -> None:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if proc.poll() is not None:
            raise RuntimeError(f"the Dask scheduler exited with status {proc.returncode}")
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.settimeout(0.5)
            if s.connect_ex((HOST, port)) == 0:
                return
        time.sleep(0.1)
    raise RuntimeError(f"the Dask scheduler did not listen on {HOST}:{port} within {timeout_s:g} s")


@contextlib.contextmanager
def local_cluster(n_workers: int = 2, timeout_s: float = 120.0, log=subprocess.DEVNULL):
    """Yield ``(address, [scheduler pid, worker pids...])`` of a running loopback cluster."""
    port = free_port()
    addr = f"tcp://{HOST}:{port}"
    env = dict(os.environ, DASK_DISTRIBUTED__WORKER__DAEMON="False")
    procs: list[subprocess.Popen] = []
    try:
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", HOST, "--port", str(port),
             "--no-dashboard"], stdout=log, stderr=log, stdin=subprocess.DEVNULL, env=env))
        _wait_port(port, procs[0], timeout_s)
        for _ in range(n_workers):
            procs.append(subprocess.Popen(
                [sys.executable, "-m", "distributed.cli.dask_worker", addr, "--nthreads", "1", "--no-nanny",
                 "--no-dashboard", "--host", HOST], stdout=log, stderr=log, stdin=subprocess.DEVNULL, env=env))
        from distributed import Client

        with Client(addr, timeout=timeout_s) as c:
            c.wait_for_workers(n_workers, timeout=timeout_s)
        yield addr, [p.pid for p in procs]
    finally:
        for p in reversed(procs):
            _stop(p)
