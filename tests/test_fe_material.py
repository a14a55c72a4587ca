"""Material data and the radial-poling rotation (the checks of the FE model's material law)."""

import numpy as np
import pytest
import yaml

from plant_sim.fe.material import axial_modulus, d31, rotated_voigt
from plant_sim.fe.tube_config import default_materials_path, load_materials

MATS = load_materials(default_materials_path())


@pytest.mark.parametrize("name, d31_pm", [("PZT-5H", -274.0), ("PZT-5A", -171.0)])
def test_d31_from_stress_charge_data(name, d31_pm):
    # the table is strain-charge data converted to stress-charge; converting back must give
    # the catalogue d31 to the 3 digits it is quoted with
    assert d31(MATS[name]) * 1e12 == pytest.approx(d31_pm, abs=1.0)


def test_axial_modulus_is_catalogue_value():
    # 1/s11^E of PZT-5H is 60.6 GPa (s11^E = 16.5e-12 1/Pa)
    assert axial_modulus(MATS["PZT-5H"]) == pytest.approx(60.6e9, rel=0.01)


def test_outward_poling_at_theta_zero_is_along_x():
    m = MATS["PZT-5H"]
    C, E, EPS = rotated_voigt(m, np.array([0.0, np.pi / 2]), 1.0)
    assert C[0, 0, 0] == pytest.approx(m["c33"])  # C_xxxx = c33 at theta = 0
    assert E[0, 0, 0] == pytest.approx(m["e33"])  # e_x,xx = e33
    assert C[1, 1, 1] == pytest.approx(m["c33"])  # theta = 90 deg: radial is y
    assert E[1, 1, 1] == pytest.approx(m["e33"])
    assert C[0, 2, 2] == pytest.approx(m["c11"])  # axial stiffness is in-plane c11
    assert EPS[0, 0, 0] == pytest.approx(m["eps33_rel"] * 8.8541878128e-12)


def test_inward_poling_flips_piezo_sign_only():
    m = MATS["PZT-5H"]
    th = np.linspace(0, 2 * np.pi, 7)
    Co, Eo, Po = rotated_voigt(m, th, 1.0)
    Ci, Ei, Pi = rotated_voigt(m, th, -1.0)
    np.testing.assert_allclose(Ci, Co, atol=1e-6 * abs(Co).max())
    np.testing.assert_allclose(Ei, -Eo, atol=1e-9 * abs(Eo).max())
    np.testing.assert_allclose(Pi, Po, atol=1e-9 * abs(Po).max())


def test_materials_file_reads_as_floats_with_plain_safe_load():
    # YAML 1.1 (PyYAML's safe_load) reads 12.72e10 as a string; the file must not rely on the
    # project's lenient loader
    raw = yaml.safe_load(default_materials_path().read_text())
    for name, entry in raw.items():
        for key, value in entry.items():
            assert type(value) is float, f"{name}.{key} = {value!r} is {type(value).__name__}"
    assert raw["PZT-5H"]["c11"] == 1.272e11
    assert load_materials(default_materials_path()) == raw
