"""The FE-modal model against beam theory, Chen's formula and the paper's numbers."""

import numpy as np
import pytest

from plant_sim.commands import coupling_db
from plant_sim.fe.beam import chen_deflection, euler_bernoulli_f1
from plant_sim.fe.fem import build_model
from plant_sim.fe.tube_config import parse_tube_config

# L/D = 60 / 5.7 = 10.5: slender enough for Euler-Bernoulli (shear costs ~1 % here)
BARE = {"tube": {"length": 0.060, "outer_diameter": 0.00635, "wall": 0.000635,
                 "material": "PZT-5H"}, "modes": 4}


def cfg(**over):
    raw = {k: (dict(v) if isinstance(v, dict) else v) for k, v in BARE.items()}
    for k, v in over.items():
        raw[k] = v
    return parse_tube_config(raw)


@pytest.fixture(scope="module")
def bare():
    c = cfg(mesh={"n_theta": 16, "n_z": 20})
    return c, build_model(c)


def test_bare_tube_first_bending_vs_euler_bernoulli(bare):
    c, m = bare
    assert m.axis[:2] == ("x", "y")
    f_eb = euler_bernoulli_f1(c)
    # Timoshenko shear and the gaps make the FE tube slightly softer than E-B: within 3 %
    assert m.f_hz[0] == pytest.approx(f_eb, rel=0.03)
    assert m.f_hz[0] < f_eb


def test_bare_tube_static_deflection_vs_chen(bare):
    c, m = bare
    # Chen's formula assumes full quadrants; the 5 deg gaps remove ~2 % of the drive
    ratio = m.static_gain_fe[0, 0] / chen_deflection(c)
    assert ratio == pytest.approx(1.0, abs=0.10)
    assert m.static_gain_fe[1, 1] == pytest.approx(m.static_gain_fe[0, 0], rel=1e-9)


def test_mesh_convergence(bare):
    _, coarse = bare
    fine = build_model(cfg(mesh={"n_theta": 24, "n_z": 32}))
    assert abs(fine.f_hz[0] / coarse.f_hz[0] - 1) < 0.01
    assert abs(fine.static_gain_fe[0, 0] / coarse.static_gain_fe[0, 0] - 1) < 0.01


@pytest.mark.parametrize("mass, diameter", [(0.002, None), (0.004, 0.012)])
def test_tip_mass_characteristic_equation(mass, diameter):
    holder = {"mass": mass, "height": 0.0}
    if diameter:
        holder["diameter"] = diameter
    c = cfg(holder=holder, mesh={"n_theta": 16, "n_z": 20})
    m = build_model(c)
    # a thin disk at the tip: J = M d^2 / 16 about a diameter (0 for a point mass)
    J = mass * (diameter or 0.0) ** 2 / 16
    assert m.f_hz[0] == pytest.approx(euler_bernoulli_f1(c, mass, J), rel=0.05)


def test_modes_are_mass_normalised_and_tagged(nominal_model):
    m = nominal_model
    x, y = m.modes_of("x"), m.modes_of("y")
    assert len(x) >= 3 and len(y) >= 3
    # each bending mode is excited by its own axis only (the rotated degenerate pairs)
    assert np.all(np.abs(m.b[x, 1]) <= 1e-9 * np.abs(m.b[x, 0]))
    assert np.all(np.abs(m.b[y, 0]) <= 1e-9 * np.abs(m.b[y, 1]))
    # the truncated model keeps >= 97 % of the full FE static gain with 12 modes
    assert m.static_gain()[0, 0] / m.static_gain_fe[0, 0] == pytest.approx(1.0, abs=0.03)


def test_nominal_assembly_is_the_papers(nominal_model):
    m = nominal_model
    assert m.f_hz[0] == pytest.approx(850.0, rel=0.03)
    assert m.axis[0] != m.axis[1] and set(m.axis[:2]) == {"x", "y"}
    assert abs(m.f_hz[1] / m.f_hz[0] - 1) < 1e-3
    assert coupling_db(m.static_gain_fe) <= -35.0


def test_test_model_shift_and_coupling(nominal_model, test_model):
    shift = 1 - test_model.f_hz[0] / nominal_model.f_hz[0]
    assert 0.01 <= shift <= 0.025
    assert coupling_db(test_model.static_gain_fe) >= coupling_db(nominal_model.static_gain_fe) + 6
    # eccentricity along the diagonal splits the bending pair into diagonal modes
    assert test_model.f_hz[1] > test_model.f_hz[0]
