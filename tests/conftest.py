"""Shared test set-up: the repository root, the working directory, and the common fixtures.

Every test runs with the repository root as its working directory (so the
documented relative paths such as ``configs/scenarios/hover.toml`` hold
wherever pytest is started: ``cd tests && pytest test_effectiveness.py``
works). Files are found through :mod:`pmrac_mav.resources`, so the bundled
configs are used when the tests run against an installed package.
"""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
"""The repository root (the directory holding pyproject.toml)."""


@pytest.fixture(autouse=True)
def _run_from_repo_root(monkeypatch):
    monkeypatch.chdir(ROOT)


@pytest.fixture(scope="session")
def vehicle_path() -> Path:
    """The default vehicle file (PX4 SIH quad-X), as bundled with the package."""
    from pmrac_mav.resources import find_vehicle

    return find_vehicle()


@pytest.fixture(scope="session")
def vehicle(vehicle_path):
    """The default vehicle, loaded and validated (frozen: safe to share)."""
    from pmrac_mav.config.vehicle import load_vehicle

    return load_vehicle(vehicle_path)


@pytest.fixture(scope="session")
def vehicle_cfg(vehicle):
    """Alias of :func:`vehicle` (the name the MAVLink tests use)."""
    return vehicle


@pytest.fixture(scope="session")
def controller_config():
    """The built-in tuned controller defaults."""
    from pmrac_mav.config.controller import ControllerConfig

    return ControllerConfig()


def stop_process(p, timeout_s: float = 30.0):
    """End a child process the test started, by its PID: SIGTERM, then SIGKILL if it does not
    exit within ``timeout_s`` (:func:`pmrac_mav.runtime.fly.stop_child`). Returns its exit code."""
    import signal

    from pmrac_mav.runtime.fly import stop_child

    stop_child(p, signal.SIGTERM, timeout_s)
    return p.returncode


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    return f'"{v}"' if isinstance(v, str) else repr(v)


def hover_scenario_toml(vehicle, duration_s: float, *, head: str = "", tail: str = "",
                        takeoff_s: float | None = None, altitude_m: float = 2.0, airborne: bool = False,
                        events=()) -> str:
    """Scenario text: start on the ground at the origin (``airborne``: hovering there already) and
    hover ``altitude_m`` up. ``head``: more top-level keys; ``tail``: more tables (``[sensors]``,
    ``[[events]]``, ...); ``events``: dicts, each an ``[[events]]`` table after ``tail``."""
    alt = f"[0.0, 0.0, {-float(altitude_m)}]"
    reference = ['kind = "hover"', f"position_ned_m = {alt}"]
    if takeoff_s is not None:
        reference.append(f"takeoff_s = {takeoff_s}")
    initial = [f"position_ned_m = {alt if airborne else '[0.0, 0.0, 0.0]'}",
               f"on_ground = {'false' if airborne else 'true'}"]
    tables = [line for ev in events for line in ["[[events]]", *(f"{k} = {_toml_value(v)}" for k, v in ev.items())]]
    parts = [head.strip(), f"duration_s = {duration_s}", f'vehicle = "{Path(vehicle).as_posix()}"',
             "[initial]", *initial, "[reference]", *reference, tail.strip(), *tables]
    return "\n".join(p for p in parts if p) + "\n"


def quat_mul(a, b):
    """Hamilton product of two [w, x, y, z] quaternions (numpy; a reference independent of the kernels)."""
    import numpy as np

    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    ])
