"""`pmrac-mav vehicle from-px4`: a vehicle TOML from a QGroundControl/PX4 .params file."""

from __future__ import annotations

import numpy as np
import pytest

from pmrac_mav.cli import main
from pmrac_mav.config.schema import load_toml
from pmrac_mav.config.vehicle import load_vehicle, vehicle_from_dict
from pmrac_mav.model.px4_params import read_params, to_toml, vehicle_from_params

HEADER = ("# Onboard parameters for Vehicle 1\n#\n# Stack: PX4 Pro\n# Vehicle: Multi-Rotor\n"
          "# Version: 1.15.0 dev\n# Git Revision: 9a0d1b2c3d4e5f60\n#\n# Vehicle-Id Component-Id Name Value Type\n")
#: PX4's SIH quad-X airframe (ROMFS .../airframes/10040_sihsim_quadx): unit CA positions, KM ±0.05,
#: and the SIH plant defaults (sih_params.c); values written as QGroundControl writes float32s.
SIH_QUAD = {
    "CA_AIRFRAME": (0, 6), "CA_ROTOR_COUNT": (4, 6), "SIH_VEHICLE_TYPE": (0, 6),
    "MPC_THR_HOVER": ("0.500000000000000000", 9), "THR_MDL_FAC": ("0.000000000000000000", 9),
    "SIH_MASS": ("1.000000000000000000", 9), "SIH_IXX": ("0.025000000372529030", 9),
    "SIH_IYY": ("0.025000000372529030", 9), "SIH_IZZ": ("0.029999999329447746", 9),
    "SIH_T_MAX": ("5.000000000000000000", 9), "SIH_Q_MAX": ("0.100000001490116119", 9),
    "SIH_L_ROLL": ("0.200000002980232239", 9), "SIH_L_PITCH": ("0.200000002980232239", 9),
    "SIH_KDV": ("1.000000000000000000", 9), "SIH_KDW": ("0.025000000372529030", 9),
    "SIH_T_TAU": ("0.050000000745058060", 9), "MC_ROLLRATE_P": ("0.150000005960464478", 9),
}
for _i, (_x, _y, _km) in enumerate([(1, 1, 0.05), (-1, -1, 0.05), (1, -1, -0.05), (-1, 1, -0.05)]):
    SIH_QUAD.update({f"CA_ROTOR{_i}_PX": (f"{_x:.18f}", 9), f"CA_ROTOR{_i}_PY": (f"{_y:.18f}", 9),
                     f"CA_ROTOR{_i}_PZ": ("0.000000000000000000", 9),
                     f"CA_ROTOR{_i}_KM": (f"{_km:.18f}", 9), f"CA_ROTOR{_i}_AZ": ("-1.000000000000000000", 9)})


def write_params(path, params: dict, drop=()):
    lines = [f"1\t1\t{k}\t{v}\t{t}" for k, (v, t) in sorted(params.items()) if k not in drop]
    path.write_text(HEADER + "\n".join(lines) + "\n")
    return path


def _args(path, *extra):
    return ["vehicle", "from-px4", str(path), "--mass", "1", "--inertia", "0.025", "0.025", "0.03", *extra]


def test_sih_parameter_file_reproduces_the_bundled_vehicle(tmp_path, capsys):
    src = write_params(tmp_path / "sih.params", SIH_QUAD)
    out = tmp_path / "v.toml"
    assert main(_args(src, "--out", str(out))) == 0
    got = load_vehicle(out)
    ref = load_vehicle("px4_sih_quadx")
    assert got.n_rotors == 4
    np.testing.assert_allclose(got.rotor_xy_m, ref.rotor_xy_m, rtol=1e-6)
    np.testing.assert_array_equal(got.spins, ref.spins)
    for key in ("mass_kg", "kappa_m", "thrust_max_n", "motor_tau_s", "thrust_curve_factor"):
        assert getattr(got, key) == pytest.approx(getattr(ref, key), rel=1e-6), key
    np.testing.assert_allclose(got.inertia, ref.inertia, rtol=1e-6)
    np.testing.assert_allclose(got.drag_lin_n_s_m, ref.drag_lin_n_s_m, rtol=1e-6)
    np.testing.assert_allclose(got.drag_rot_n_m_s_rad, ref.drag_rot_n_m_s_rad, rtol=1e-6)
    text = out.read_text()
    assert "SIH_T_MAX" in text and "SIH_Q_MAX / SIH_T_MAX" in text and "given (--mass)" in text
    assert "MPC_THR_HOVER = 0.5 consistent" in capsys.readouterr().err
    # an existing output is not overwritten without --force
    assert main(_args(src, "--out", str(out))) == 2
    assert "--force" in capsys.readouterr().err


def test_real_vehicle_without_sih_uses_the_hover_throttle(tmp_path, capsys):
    """No SIH_*: the thrust limit comes from MPC_THR_HOVER and the mass; CA positions are metres."""
    p = {k: v for k, v in SIH_QUAD.items() if not k.startswith("SIH_")}
    for i, (x, y) in enumerate([(0.1, 0.12), (-0.1, -0.12), (0.1, -0.12), (-0.1, 0.12)]):
        p[f"CA_ROTOR{i}_PX"], p[f"CA_ROTOR{i}_PY"] = (str(x), 9), (str(y), 9)
    p["MPC_THR_HOVER"] = ("0.35", 9)
    src = write_params(tmp_path / "real.params", p)
    assert main(_args(src)) == 2  # the motor time constant is in no PX4 parameter of a real vehicle
    assert "motor time constant unknown" in capsys.readouterr().err
    imp = vehicle_from_params(read_params(src), mass_kg=0.8, inertia_kg_m2=(0.004, 0.005, 0.008),
                              file=src, motor_tau_s=0.03)
    v = imp.values
    assert v["thrust_max_n"] == pytest.approx(0.8 * 9.80665 / (4 * 0.35))
    assert v["kappa_m"] == pytest.approx(0.05)
    assert "assumption" in imp.sources["drag_lin_n_s_m"]
    assert [r[:3] for r in imp.rotors][1] == (-0.1, -0.12, 1)
    out = tmp_path / "o.toml"
    out.write_text(to_toml(imp, str(src)))
    data = load_toml(out)
    assert vehicle_from_dict(data).thrust_max_n == pytest.approx(v["thrust_max_n"])


@pytest.mark.parametrize("change, needle", [
    ({"CA_ROTOR_COUNT": (5, 6)}, "CA_ROTOR_COUNT = 5"),
    ({"CA_AIRFRAME": (1, 6)}, "not a multirotor"),
    ({"CA_ROTOR2_AX": ("0.5", 9)}, "is not -z"),
    ({"CA_ROTOR1_KM": ("0.03", 9)}, "magnitudes differ"),
    ({"CA_ROTOR1_KM": ("0", 9)}, "spin direction is unknown"),
    ({"SIH_MASS": ("1.5", 9)}, "disagrees with SIH_MASS"),
    ({"SIH_IZZ": ("0.06", 9)}, "disagrees with SIH_IZZ"),
    ({"MPC_THR_HOVER": ("0.8", 9)}, "MPC_THR_HOVER = 0.8 gives"),
    ({"CA_ROTOR3_PZ": ("0.2", 9)}, "only coplanar"),
    ({"SIH_VEHICLE_TYPE": (4, 6)}, "simulates 6 rotors"),
    ({"SIH_VEHICLE_TYPE": (2, 6)}, "is not a SIH multirotor"),
])
def test_inconsistent_parameters_are_one_line_errors(tmp_path, capsys, change, needle):
    src = write_params(tmp_path / "bad.params", {**SIH_QUAD, **change})
    assert main(_args(src)) == 2
    err = capsys.readouterr().err
    assert needle in err and err.count("\n") == 1 and "Traceback" not in err


def test_missing_and_malformed_inputs(tmp_path, capsys):
    src = write_params(tmp_path / "m.params", SIH_QUAD, drop=("CA_ROTOR_COUNT",))
    assert main(_args(src)) == 2
    assert "CA_ROTOR_COUNT missing" in capsys.readouterr().err
    src = write_params(tmp_path / "k.params", SIH_QUAD, drop=("CA_ROTOR2_KM",))
    assert main(_args(src)) == 2
    assert "CA_ROTOR2_KM missing" in capsys.readouterr().err
    bad = tmp_path / "x.params"
    bad.write_text(HEADER + "1\t1\tCA_ROTOR_COUNT\tfour\t6\n")
    assert main(_args(bad)) == 2
    assert "line 9: CA_ROTOR_COUNT: value 'four' is not a number" in capsys.readouterr().err
    bad.write_text(HEADER + "1 1 CA_ROTOR_COUNT\n")
    assert main(_args(bad)) == 2
    assert "line 9: expected" in capsys.readouterr().err
    assert main(_args(tmp_path / "none.params")) == 2
    assert "no such file" in capsys.readouterr().err
    assert main(["vehicle", "from-px4", str(src), "--mass", "-1", "--inertia", "1", "1", "1"]) == 2
    assert "--mass must be > 0" in capsys.readouterr().err


def test_hexa_and_octo_files(tmp_path):
    """CA_ROTOR_COUNT 6 (PX4's SIH hexacopter 10044_sihsim_hex) and 8 (airframe 8001_octo_x, metres)."""
    hexa = {k: v for k, v in SIH_QUAD.items() if not k.startswith("CA_ROTOR")}
    hexa.update({"CA_ROTOR_COUNT": (6, 6), "SIH_VEHICLE_TYPE": (4, 6), "SIH_MASS": ("1.2", 9),
                 "MPC_THR_HOVER": ("0.4", 9)})
    pat = [(0.866, 0.5, 0.05), (0, 1, -0.05), (-0.866, 0.5, 0.05), (-0.866, -0.5, -0.05), (0, -1, 0.05),
           (0.866, -0.5, -0.05)]
    for i, (x, y, km) in enumerate(pat):
        hexa.update({f"CA_ROTOR{i}_PX": (str(x), 9), f"CA_ROTOR{i}_PY": (str(y), 9), f"CA_ROTOR{i}_KM": (str(km), 9)})
    src = write_params(tmp_path / "hex.params", hexa)
    imp = vehicle_from_params(read_params(src), mass_kg=1.2, inertia_kg_m2=(0.025, 0.025, 0.03), file=src)
    assert len(imp.rotors) == 6
    assert imp.rotors[0][:3] == pytest.approx((0.866 * 0.2, 0.5 * 0.2, 1))
    out = tmp_path / "hex.toml"
    out.write_text(to_toml(imp, str(src)))
    v = vehicle_from_dict(load_toml(out))
    assert v.n_rotors == 6 and v.spins.sum() == 0
    octo = {k: v for k, v in SIH_QUAD.items() if not k.startswith(("CA_ROTOR", "SIH_"))}
    octo.update({"CA_ROTOR_COUNT": (8, 6), "MPC_THR_HOVER": ("0.3", 9)})
    import math
    for i in range(8):
        a = math.radians(22.5 + 45 * i)
        octo.update({f"CA_ROTOR{i}_PX": (f"{0.3 * math.cos(a):.6f}", 9), f"CA_ROTOR{i}_PY": (f"{0.3 * math.sin(a):.6f}", 9),
                     f"CA_ROTOR{i}_KM": (("0.05" if i % 2 else "-0.05"), 9)})
    src = write_params(tmp_path / "octo.params", octo)
    imp = vehicle_from_params(read_params(src), mass_kg=2.5, inertia_kg_m2=(0.05, 0.05, 0.09), file=src,
                              motor_tau_s=0.04)
    out.write_text(to_toml(imp, str(src)))
    v = vehicle_from_dict(load_toml(out))
    assert v.n_rotors == 8 and v.thrust_max_n == pytest.approx(2.5 * 9.80665 / (8 * 0.3))
