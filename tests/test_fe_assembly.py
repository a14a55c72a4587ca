"""The batched assembly against scikit-fem's own forms, and basic FE identities."""

import numpy as np
import pytest
from skfem import Basis, BilinearForm, ElementHex2, ElementVector, asm
from skfem.helpers import ddot, sym_grad, trace

from plant_sim.fe.assembly import assemble
from plant_sim.fe.mesh import build_tube_mesh
from plant_sim.fe.tube_config import Mesh, Tube

TUBE = Tube(0.02, 0.00635, 0.000635, "PZT-5H", 5.0, (0.0, 0.0))


def isotropic(E=70e9, nu=0.3):
    lam, mu = E * nu / ((1 + nu) * (1 - 2 * nu)), E / (2 * (1 + nu))
    mat = {
        "density": 2700.0, "c11": lam + 2 * mu, "c12": lam, "c13": lam, "c33": lam + 2 * mu,
        "c44": mu, "c66": mu, "e31": 0.0, "e33": 0.0, "e15": 0.0,
        "eps11_rel": 10.0, "eps33_rel": 10.0,
    }
    return mat, lam, mu


def test_stiffness_matches_scikit_fem_forms():
    mat, lam, mu = isotropic()
    tm = build_tube_mesh(TUBE, Mesh(n_theta=8, n_z=3))
    fe = assemble(tm, mat, 1.0, quad_order=4)

    @BilinearForm
    def elasticity(u, v, w):
        eps_u, eps_v = sym_grad(u), sym_grad(v)
        return 2 * mu * ddot(eps_u, eps_v) + lam * trace(eps_u) * trace(eps_v)

    vb = Basis(tm.mesh, ElementVector(ElementHex2()), intorder=4)
    K_ref = asm(elasticity, vb)
    # scikit-fem's vector DOF numbering: map ours (3 n + c) onto its nodal_dofs
    order = np.empty(3 * tm.n_nodes, int)
    sdofs = Basis(tm.mesh, ElementHex2(), intorder=4).element_dofs  # (27, e)
    vdofs = vb.element_dofs  # (81, e), component-interleaved per local node
    for c in range(3):
        order[3 * sdofs.ravel() + c] = vdofs[c::3].ravel()
    K_ours_in_ref = K_ref[order][:, order]
    diff = abs(fe.K_uu - K_ours_in_ref).max()
    assert diff <= 1e-12 * abs(K_ref).max()


def test_fe_identities():
    from plant_sim.fe.tube_config import default_materials_path, load_materials

    mat = load_materials(default_materials_path())["PZT-5H"]
    tm = build_tube_mesh(TUBE, Mesh(n_theta=24, n_z=3))
    fe = assemble(tm, mat, 1.0)
    for A in (fe.K_uu, fe.K_pp, fe.M):
        assert abs(A - A.T).max() <= 1e-13 * abs(A).max()
    nu = fe.M.shape[0]
    tx = np.zeros(nu)
    tx[0::3] = 1.0
    # total mass = rho * volume of the quadratic wall (exact volume checked below)
    b = Basis(tm.mesh, ElementHex2(), intorder=4)
    assert tx @ fe.M @ tx == pytest.approx(mat["density"] * b.dx.sum(), rel=1e-12)
    # rigid translation and rotation cost no strain energy; a uniform potential no field
    x, y = tm.mesh.doflocs[0], tm.mesh.doflocs[1]
    rz = np.zeros(nu)
    rz[0::3], rz[1::3] = -y, x
    assert abs(fe.K_uu @ tx).max() <= 1e-12 * abs(fe.K_uu).max()
    assert abs(fe.K_uu @ rz).max() <= 1e-12 * abs(fe.K_uu).max() * TUBE.r_out
    ones = np.ones(tm.n_nodes)
    assert abs(fe.K_pp @ ones).max() <= 1e-12 * abs(fe.K_pp).max()
    # the dielectric block is negative definite on non-constant potentials
    p = np.cos(np.arctan2(y, x))
    assert p @ fe.K_pp @ p < 0


def test_mesh_volume_and_electrodes():
    tm = build_tube_mesh(TUBE, Mesh(n_theta=16, n_z=4))
    b = Basis(tm.mesh, ElementHex2(), intorder=4)
    vol = np.pi * (TUBE.r_out**2 - TUBE.r_in**2) * TUBE.length
    # mid-side nodes on the cylinders: a quadratic arc over the widest element here (28.3 deg)
    # is short by ~d^4/500 ~ 1e-4 of the area, where straight-sided elements (chords) would be
    # short by d^2/6 ~ 1.3 %
    widest = np.radians((90 - 5) / 3)
    assert b.dx.sum() == pytest.approx(vol, rel=widest**4 / 100)
    assert abs(b.dx.sum() / vol - 1) < 0.05 * widest**2 / 6
    sets = [set(tm.electrode(k)) for k in ("x+", "y+", "x-", "y-")]
    assert all(len(s) == len(sets[0]) > 0 for s in sets)
    assert not set.intersection(*sets[:2]) and not set.intersection(sets[0], sets[2])
    # the gap between electrodes is the configured 5 degrees
    th = np.sort(np.mod(tm.theta[list(sets[0])], 2 * np.pi))
    th = np.angle(np.exp(1j * th))
    assert np.degrees(th.max() - th.min()) == pytest.approx(90.0 - 5.0, abs=1e-6)
