"""First-order x/y coupling of a real tube: electrode misalignment and drive imbalance.

The static gains here are the full FE static solve (what a model's ``static_gain_fe`` is),
on a coarse mesh (16 elements around, 8 along: ~0.5 s each) so that the file stays fast.
"""

import json
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse.linalg as spla
import yaml

from plant_sim.commands import coupling_db
from plant_sim.fe.beam import beam_static_gain
from plant_sim.fe.fem import reduce_system, saddle, static_deflection
from plant_sim.fe.mesh import build_tube_mesh, theta_vertices
from plant_sim.fe.tube_config import parse_tube_config
from plant_sim.schema import ConfigError

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
NOMINAL = yaml.safe_load((CONFIGS / "tube-nominal.yaml").read_text())
COARSE = {"n_theta": 16, "n_z": 8}


def config(mesh=COARSE, **tube):
    raw = json.loads(json.dumps(NOMINAL))
    raw["tube"].update(tube)
    raw["mesh"] = dict(mesh)
    return parse_tube_config(raw)


def static_gain(**tube) -> np.ndarray:
    """(2, 2) full FE static gain (m/V) of the nominal assembly with these tube keys."""
    r = reduce_system(config(**tube))
    return static_deflection(r, spla.splu(saddle(r)))


def x_to_y(g: np.ndarray) -> float:
    return g[1, 0] / g[0, 0]


@pytest.fixture(scope="module")
def perfect():
    return static_gain()


def test_perfect_tube_does_not_couple(perfect):
    # mirror symmetric about x and y: the coupling is round-off (-216 dB measured)
    assert coupling_db(perfect) < -150.0


def test_drive_imbalance_alone_does_not_couple(perfect):
    # the imbalance adds a common mode on both x electrodes: symmetric, so it only extends
    # the tube axially; the lateral gain does not change either
    g = static_gain(drive_imbalance=[0.05, -0.03])
    assert coupling_db(g) < -150.0 and coupling_db(g.T) < -150.0
    assert g[0, 0] == pytest.approx(perfect[0, 0], rel=1e-9)


def test_rotated_pattern_turns_the_bend(perfect):
    # the mesh turns with the electrodes and the tube is axisymmetric, so the bend turns by
    # exactly the pattern's angle: x->y = tan(a), y->x = -tan(a), |gain| unchanged
    # (measured: tan to 3e-9, so 1e-6 is round-off with room)
    for a in (0.5, 1.0):
        g = static_gain(electrode_rotation_deg=a)
        t = np.tan(np.radians(a))
        assert x_to_y(g) == pytest.approx(t, rel=1e-6)
        assert g[0, 1] / g[1, 1] == pytest.approx(-t, rel=1e-6)
        assert np.hypot(g[0, 0], g[1, 0]) == pytest.approx(perfect[0, 0], rel=1e-6)


def test_rotation_coupling_is_first_order():
    small, double = (x_to_y(static_gain(electrode_rotation_deg=a)) for a in (0.4, 0.8))
    # first order: doubling the angle doubles |G_yx| (tan: 2.0001 at these angles)
    assert double / small == pytest.approx(2.0, rel=0.01)


def test_single_quadrant_offset_is_first_order():
    # shifting the x+ electrode turns the x drive; its neighbour gaps change with it (one 4.5,
    # one 5.5 deg for 0.5 deg), so it gives 63 % of the naive half-turn 0.5 sin(offset)
    c1, c2 = (x_to_y(static_gain(quadrant_offsets_deg=[o, 0, 0, 0])) for o in (0.5, 1.0))
    assert c1 > 0 and c2 / c1 == pytest.approx(2.0, rel=0.03)
    naive = 0.5 * np.sin(np.radians(0.5))
    assert 0.4 * naive < c1 < 0.9 * naive  # measured 0.63: between "gaps shared" and "no fringing"


def test_imbalance_couples_at_first_order_with_the_bore_offset():
    # bore offset along y: the x drive alone cannot bend the tube in y (mirror x -> -x), but
    # the common mode of the imbalance bends it towards the thinner wall, in y
    e = 30e-6
    c0, c1, c2 = (x_to_y(static_gain(eccentricity=[0.0, e], drive_imbalance=[d, 0.0]))
                  for d in (0.0, 0.02, 0.04))
    assert abs(c0) < 1e-8  # -144 dB measured: the mirror symmetry, up to round-off
    # linear in the imbalance: the input pattern is linear in d (superposition), so exactly
    assert c2 / c1 == pytest.approx(2.0, rel=1e-6)
    assert c1 > 0  # towards the thinner wall (the bore moved to +y)
    # and first order in the offset too: half the offset, half the coupling (measured 2.0004)
    half = x_to_y(static_gain(eccentricity=[0.0, e / 2], drive_imbalance=[0.02, 0.0]))
    assert c1 / half == pytest.approx(2.0, rel=0.01)
    # the beam reference with the exact eccentric section: FE/beam = 1.020 measured (the beam
    # has no fringing field, no hoop stress); 4 % allows twice that
    ref = x_to_y(beam_static_gain(config(eccentricity=[0.0, e], drive_imbalance=[0.02, 0.0])))
    assert c1 / ref == pytest.approx(1.0, abs=0.04)


def test_bore_offset_coupling_is_second_order_and_matches_the_section():
    c_half, c_full = (x_to_y(static_gain(eccentricity=[e, e])) for e in (15e-6, 30e-6))
    # odd in ex and in ey: ~ ex ey / (2 h^2), doubling both quadruples it (4.003 measured)
    assert c_full / c_half == pytest.approx(4.0, rel=0.01)
    # exact eccentric annulus (beam_static_gain): -58.39 dB; FE (this mesh) -58.74 dB, the
    # full mesh of tube-test.yaml -58.76 dB: 0.35 dB apart; 0.6 dB bound
    ref = coupling_db(beam_static_gain(config(eccentricity=[30e-6, 30e-6])))
    assert ref == pytest.approx(-58.4, abs=0.05)
    assert 20 * np.log10(c_full) == pytest.approx(ref, abs=0.6)


def test_beam_reference_is_second_order_in_the_offset():
    # the exact section against its leading-order term ex ey / (2 h^2) (-59.05 dB for 30 um):
    # the next terms are O(e/h) = 5 % smaller; and doubling both offsets gives +12.04 dB
    ref = [coupling_db(beam_static_gain(config(eccentricity=[e, e]))) for e in (15e-6, 30e-6)]
    h = NOMINAL["tube"]["wall"]
    assert ref[1] == pytest.approx(20 * np.log10(30e-6**2 / (2 * h**2)), abs=1.0)
    assert ref[1] - ref[0] == pytest.approx(20 * np.log10(4.0), abs=0.05)


def test_mesh_follows_the_rotated_electrodes():
    cfg = config(electrode_rotation_deg=2.0, quadrant_offsets_deg=[0.0, 1.0, 0.0, -0.5])
    tm = build_tube_mesh(cfg.tube, cfg.mesh)
    half = np.pi / 4 - np.radians(cfg.tube.electrode_gap_deg) / 2
    centres = cfg.tube.electrode_centres()
    assert centres["y+"] == pytest.approx(np.radians(90 + 2 + 1))
    th = theta_vertices(16, np.radians(cfg.tube.electrode_gap_deg), centres)
    for name, c in centres.items():
        nodes = tm.electrode(name)
        d = np.angle(np.exp(1j * (tm.theta[nodes] - c)))
        # the electrode spans exactly its arc, from element edge to element edge
        assert d.min() == pytest.approx(-half) and d.max() == pytest.approx(half)
        assert np.any(np.isclose(np.angle(np.exp(1j * (th - c + half))), 0.0, atol=1e-12))
        assert nodes.size == tm.electrode("x+").size
    # gap after each quadrant = 5 deg + offset of the next - its own: x+ -> y+ 6, y+ -> x- 4,
    # x- -> y- 4.5, y- -> x+ 5.5 deg
    gaps = np.degrees(np.diff(np.append(th, th[0] + 2 * np.pi)))[3::4]
    np.testing.assert_allclose(gaps, [6.0, 4.0, 4.5, 5.5], atol=1e-9)
    # the bore offset and the wall stay in the lab frame: outer nodes on the outer circle
    outer = tm.outer()
    r = np.hypot(*tm.mesh.doflocs[:2, outer])
    np.testing.assert_allclose(r, cfg.tube.r_out, rtol=1e-12)


@pytest.mark.parametrize(
    "tube, field, words",
    [
        ({"electrode_rotation_deg": 45}, "tube.electrode_rotation_deg", "must be <= 10, got 45"),
        ({"electrode_rotation_deg": "1"}, "tube.electrode_rotation_deg", "number"),
        ({"quadrant_offsets_deg": [0, 0, 0]}, "tube.quadrant_offsets_deg", "list of 4"),
        ({"quadrant_offsets_deg": [0, 0, -12, 0]}, "tube.quadrant_offsets_deg[2]", ">= -10"),
        ({"quadrant_offsets_deg": [0, 0, float("inf"), 0]}, "tube.quadrant_offsets_deg[2]", "finite"),
        ({"quadrant_offsets_deg": [6, 0, 0, 0]}, "tube.quadrant_offsets_deg",
         "gap between x+ and y+ would be -1 deg"),
        ({"quadrant_offsets_deg": [0, -5, 0, 0]}, "tube.quadrant_offsets_deg",
         "gap between x+ and y+ would be 0"),
        ({"drive_imbalance": [1.5, 0]}, "tube.drive_imbalance[0]", "must be <= 1, got 1.5"),
        ({"drive_imbalance": [0.1]}, "tube.drive_imbalance", "list of 2"),
    ],
)
def test_bad_imperfection_names_field(tube, field, words):
    with pytest.raises(ConfigError) as ei:
        config(**tube)
    assert ei.value.field == field
    assert words in ei.value.reason
