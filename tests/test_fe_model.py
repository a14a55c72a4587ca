"""The FE-modal model against beam theory, Chen's formula and the paper's numbers."""

from pathlib import Path

import numpy as np
import pytest

from plant_sim.commands import coupling_db
from plant_sim.fe.beam import TipBody, chen_deflection, euler_bernoulli_f1, holder_body, timoshenko_f1
from plant_sim.fe.fem import build_model
from plant_sim.fe.tube_config import load_tube_config, parse_tube_config

CONFIGS = Path(__file__).resolve().parents[1] / "configs"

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
    # measured FE/E-B = 0.9909 (-0.91 %): shear -1.50 % (Timoshenko, below), piezo stiffening
    # +0.21 % (FE with e = 0: 888.06 Hz), 3-D and Cowper's k +0.39 %. The bound is the measured
    # figure +-0.3 points, a third of the effect: a changed shear, clamp or gap model fails it
    assert m.f_hz[0] / euler_bernoulli_f1(c) == pytest.approx(0.9909, abs=0.003)


def test_bare_tube_first_bending_vs_timoshenko(bare):
    c, m = bare
    # Timoshenko 884.62 Hz; FE 889.97 Hz is 0.60 % above: +0.21 % piezo stiffening (the beam
    # uses the short-circuit E = 1/s^E_22), +0.39 % 3-D (clamped face, Cowper's isotropic k for
    # an anisotropic wall). Bound: the measured +0.60 % +-0.3 points
    assert m.f_hz[0] / timoshenko_f1(c) - 1 == pytest.approx(0.0060, abs=0.003)


def test_bare_tube_static_deflection_vs_chen(bare):
    c, m = bare
    # Chen's formula assumes full quadrants; the 5 deg gaps remove ~2 % of the drive:
    # measured FE/Chen = 0.979 (0.96 with 10 deg gaps, measured). Bound +-0.01, half the
    # effect of the gaps
    ratio = m.static_gain_fe[0, 0] / chen_deflection(c)
    assert ratio == pytest.approx(0.979, abs=0.01)
    assert m.static_gain_fe[1, 1] == pytest.approx(m.static_gain_fe[0, 0], rel=1e-9)


def test_mesh_convergence(bare):
    _, coarse = bare
    fine = build_model(cfg(mesh={"n_theta": 24, "n_z": 32}))
    # measured: f1 -0.038 %, static gain +0.116 % from 16/20 to 24/32; bounds 2.5x that, so a
    # mesh that converges worse (e.g. straight-sided or ungraded elements) fails
    assert abs(fine.f_hz[0] / coarse.f_hz[0] - 1) < 0.001
    assert abs(fine.static_gain_fe[0, 0] / coarse.static_gain_fe[0, 0] - 1) < 0.0025


@pytest.mark.parametrize("mass, diameter", [(0.002, None), (0.004, 0.012)])
def test_tip_mass_characteristic_equation(mass, diameter):
    holder = {"mass": mass, "height": 0.0}
    if diameter:
        holder["diameter"] = diameter
    c = cfg(holder=holder, mesh={"n_theta": 16, "n_z": 20})
    m = build_model(c)
    # a thin disk at the tip: J = M d^2 / 16 about a diameter (0 for a point mass)
    J = mass * (diameter or 0.0) ** 2 / 16
    # measured FE/E-B - 1 = -0.54 % (2 g) and -0.41 % (4 g disk): shear, as for the bare tube;
    # bound: -0.5 % +-0.3 points
    assert m.f_hz[0] / euler_bernoulli_f1(c, mass, J) - 1 == pytest.approx(-0.005, abs=0.003)
    # Timoshenko with the same tip body: the FE is above it by the bare tube's +0.6 % (measured
    # +0.51 %, +0.56 %); same bound as the bare tube
    assert m.f_hz[0] / timoshenko_f1(c, TipBody(mass, J, 0.0)) - 1 == pytest.approx(0.0060, abs=0.003)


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
    assert m.f_hz[0] == pytest.approx(850.0, rel=0.03)  # the paper's figure, to its precision
    assert m.axis[0] != m.axis[1] and set(m.axis[:2]) == {"x", "y"}
    assert abs(m.f_hz[1] / m.f_hz[0] - 1) < 1e-3
    # a perfect tube: the coupling is round-off (-220 dB measured)
    assert coupling_db(m.static_gain_fe) < -150.0


@pytest.mark.parametrize("mass, inertia", [(0.0, 0.0), (0.002, 0.0), (0.00118, 1.1e-8)])
def test_timoshenko_reference_reduces_to_euler_bernoulli(mass, inertia):
    # a 1000x stiffer shear modulus and no rotary inertia of the section leave Euler-Bernoulli:
    # the frequency equation and its tip-body boundary conditions against the closed-form one
    # (shear then costs 1.5e-5; measured differences <= 7e-5)
    c = cfg()
    c.material_data["c66"] *= 1000.0
    f_t = timoshenko_f1(c, TipBody(mass, inertia, 0.0), rotary_inertia=False)
    assert f_t == pytest.approx(euler_bernoulli_f1(c, mass, inertia), rel=2e-4)


def test_nominal_assembly_vs_timoshenko(nominal_model):
    # the holder and sample as one rigid body whose centre of mass is 2.35 mm above the top:
    # Timoshenko 843.05 Hz, FE 848.08 Hz (+0.60 %, the bare tube's +0.6 %); bound +-0.3 points
    cfg = load_tube_config(CONFIGS / "tube-nominal.yaml")
    f_t = timoshenko_f1(cfg, holder_body(cfg))
    assert f_t == pytest.approx(843.0, abs=0.5)
    assert nominal_model.f_hz[0] / f_t - 1 == pytest.approx(0.0060, abs=0.003)


def test_test_model_shift_and_coupling(nominal_model, test_model):
    # the paper's test model: eigenfrequencies 1-2 % lower (measured 1.59 %), static x->y
    # coupling about -30 dB (Fig. 4; measured -30.3 dB, see the config for each imperfection)
    shift = 1 - test_model.f_hz[0] / nominal_model.f_hz[0]
    assert 0.01 <= shift <= 0.02
    assert coupling_db(test_model.static_gain_fe) == pytest.approx(-30.0, abs=3.0)
    # the other way round as well: -31.6 dB (the rotation alone; the x- quadrant acts on x)
    assert coupling_db(test_model.static_gain_fe[::-1, ::-1]) == pytest.approx(-30.0, abs=3.0)
    # eccentricity along the diagonal splits the bending pair into diagonal modes
    assert test_model.f_hz[1] > test_model.f_hz[0]
