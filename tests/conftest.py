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
