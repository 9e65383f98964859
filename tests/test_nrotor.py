"""n-rotor vehicles (4, 6, 8 coplanar rotors): the vehicle model and its validation."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pmrac_mav.config.schema import ConfigError
from pmrac_mav.config.vehicle import RotorConfig, load_vehicle


@pytest.mark.parametrize("name, n", [("px4_sih_quadx", 4), ("hexa_x", 6), ("octo_x", 8)])
def test_bundled_vehicles_load(name, n):
    v = load_vehicle(name)
    assert v.n_rotors == n
    assert v.spins.sum() == 0
    # all rotors on one circle (the PX4 X geometries are regular)
    r = np.hypot(v.rotor_xy_m[:, 0], v.rotor_xy_m[:, 1])
    assert np.allclose(r, r[0], rtol=0.01)


def _with_rotors(rotors):
    return dataclasses.replace(load_vehicle("hexa_x"), rotors=tuple(rotors))


def test_rejects_unsupported_counts_and_bad_geometry():
    v = load_vehicle("hexa_x")
    with pytest.raises(ConfigError, match="5 rotors: supported are 4, 6, 8"):
        _with_rotors(v.rotors[:5]).validate()
    bad = list(v.rotors)
    bad[1] = dataclasses.replace(bad[1], z_m=0.1)
    with pytest.raises(ConfigError, match="not coplanar"):
        _with_rotors(bad).validate()
    bad = list(v.rotors)
    bad[1] = dataclasses.replace(bad[0], spin=-bad[0].spin)
    with pytest.raises(ConfigError, match="same position"):
        _with_rotors(bad).validate()
    bad = list(v.rotors)
    bad[1] = dataclasses.replace(bad[1], spin=-bad[1].spin)
    with pytest.raises(ConfigError, match="as many of each"):
        _with_rotors(bad).validate()
    # six rotors on one line: no pitch moment
    line = [RotorConfig(x_m=0.0, y_m=0.1 * (i - 2.5), spin=(-1) ** i) for i in range(6)]
    with pytest.raises(ConfigError, match="rank < 4"):
        _with_rotors(line).validate()
