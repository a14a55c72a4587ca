"""FE model of the tube assembly reduced to a modal model (paper §2, eq. 1–10).

Steps: mesh → assembly of eq. (1) → boundary conditions (clamped base, grounded inner
electrode, equipotential quadrant electrodes, rigid holder) → static condensation of the
interior potentials (eq. 3–5) without forming dense matrices → input matrix
``beta = -H_sp`` (eq. 7) from one sparse solve per electrode pattern → shift-invert
eigen-solve of eq. (9) on the sparse saddle matrix → modal truncation (eq. 10) with the
degenerate x/y bending pairs rotated so that each mode is excited by one axis.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from skfem import ElementHex2, FacetBasis, LinearForm

from plant_sim import __version__
from plant_sim.fe.assembly import assemble
from plant_sim.fe.holder import rigid_mass_matrix, rigid_tie, sample_point_output, structural_map
from plant_sim.fe.mesh import build_tube_mesh
from plant_sim.fe.tube_config import TubeConfig
from plant_sim.modal import ModalModel

__all__ = ["DEGENERATE_RTOL", "TAG_RATIO", "Reduced", "electrode_patterns",
           "reduce_system", "saddle", "input_matrix", "static_deflection", "eigenmodes", "align_pairs",
           "tag_axes", "build_model"]


log = logging.getLogger(__name__)
DEGENERATE_RTOL = 1e-7  # a pair this close is one eigenspace (mesh symmetry), not a split pair
TAG_RATIO = 10.0  # a mode is tagged with an axis when that input excites it 10x more


@dataclass
class Reduced:
    """Structural DOFs q after boundary conditions, with the condensation pieces."""

    Ks: sp.csc_matrix
    Ms: sp.csc_matrix
    Ksi: sp.csc_matrix
    Kii: sp.csc_matrix
    Ksp: np.ndarray  # (n_q, 2) coupling of q to the two electrode patterns
    Kip: np.ndarray  # (n_i, 2)
    Gamma: np.ndarray  # (2, n_q) output rows, eq. (8)
    n_dofs: int  # u + phi DOFs of the FE model before constraints


def _top_weights(tm, top_nodes: np.ndarray) -> np.ndarray:
    """Area weights of the top-face nodes (for the mean lateral displacement of a bare top)."""
    L = tm.length
    facets = tm.mesh.facets_satisfying(lambda x: x[2] > L * (1 - 1e-9))
    fb = FacetBasis(tm.mesh, ElementHex2(), facets=facets, intorder=4)
    w = LinearForm(lambda v, _: v).assemble(fb)
    return w[top_nodes] / w[top_nodes].sum()


def electrode_patterns(n_nodes: int, elec: dict[str, np.ndarray],
                       imbalance: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """Electrode potentials per unit input, the two columns that define ``beta`` (eq. 7).

    Twin-electrode drive with amplifier gain mismatch ``(dx, dy)``: column 0 (``u_x = 1 V``)
    puts ``1 + dx`` on x+ and ``-(1 - dx)`` on x-, column 1 likewise on y+ / y-; a perfect
    drive (``d = 0``) is +-1. The mismatch is the differential drive plus a common mode
    ``d`` on both electrodes of the axis.

    Parameters
    ----------
    n_nodes : int
        Potential DOFs (one per node).
    elec : dict
        Node indices of the electrodes ``x+``, ``x-``, ``y+``, ``y-``.
    imbalance : (float, float)
        ``(dx, dy)``, dimensionless.

    Returns
    -------
    (n_nodes, 2) array of potentials in V per V of input.
    """
    dx, dy = imbalance
    pattern = np.zeros((n_nodes, 2))
    pattern[elec["x+"], 0], pattern[elec["x-"], 0] = 1.0 + dx, -(1.0 - dx)
    pattern[elec["y+"], 1], pattern[elec["y-"], 1] = 1.0 + dy, -(1.0 - dy)
    return pattern


def reduce_system(cfg: TubeConfig) -> Reduced:
    say = log.info
    tube = cfg.tube
    tm = build_tube_mesh(tube, cfg.mesh)
    n_el = tm.mesh.t.shape[1]
    say(f"mesh: {n_el} Hex2 elements, {tm.n_nodes} nodes")
    sign = 1.0 if tube.poling == "outward" else -1.0
    last = [-1]

    def asm_progress(frac: float) -> None:
        pct = int(frac * 4) * 25
        if pct != last[0]:
            last[0] = pct
            say(f"assembling K_uu, K_uphi, K_phiphi, M: {pct}%")

    fe = assemble(tm, cfg.material_data, sign, cfg.mesh.quad_order, progress=asm_progress)
    n = tm.n_nodes
    top = tm.top()
    centre = np.array([0.0, 0.0, tube.length])
    tie = rigid_tie(tm.mesh.doflocs[:, top], centre) if cfg.holder is not None else None
    T, free = structural_map(n, tm.base(), top, tie)
    Ks = (T.T @ fe.K_uu @ T).tocsc()
    Ms = (T.T @ fe.M @ T).tolil()
    if cfg.holder is not None:
        nq = T.shape[1]
        Ms[nq - 6:, nq - 6:] = Ms[nq - 6:, nq - 6:].toarray() + rigid_mass_matrix(cfg.holder, tube)
        Gamma = np.zeros((2, nq))
        Gamma[:, nq - 6:] = sample_point_output(cfg.holder)
    else:
        wts = _top_weights(tm, top)
        G_full = np.zeros((2, 3 * n))
        G_full[0, 3 * top] = wts
        G_full[1, 3 * top + 1] = wts
        Gamma = np.asarray((sp.csr_matrix(G_full) @ T).todense())
    # potentials: inner = ground, four electrodes, the rest interior (condensed)
    elec = {k: tm.electrode(k) for k in ("x+", "x-", "y+", "y-")}
    role = np.zeros(n, int)  # 0 interior, 1 ground, 2 electrode
    role[tm.inner()] = 1
    for idx in elec.values():
        if np.any(role[idx] != 0):
            raise RuntimeError("electrode nodes overlap ground or another electrode")
        role[idx] = 2
    interior = np.flatnonzero(role == 0)
    pattern = electrode_patterns(n, elec, tube.drive_imbalance)
    # Scale the potentials so the saddle blocks are of one magnitude (K_uu ~ 1e10 N/m,
    # K_phiphi ~ 1e-8 F): unscaled, LU loses ~7 digits and breaks the x/y symmetry at 1e-6.
    alpha = np.sqrt(np.abs(Ks.diagonal()).mean() / np.abs(fe.K_pp.diagonal()).mean())
    Kup_T = (T.T @ fe.K_up).tocsc() * alpha
    Kpp = fe.K_pp.tocsr() * alpha**2
    pattern = pattern / alpha  # the scaled potential of a 1 V pattern
    return Reduced(
        Ks=Ks,
        Ms=Ms.tocsc(),
        Ksi=Kup_T[:, interior].tocsc(),
        Kii=Kpp[interior][:, interior].tocsc(),
        Ksp=np.asarray(Kup_T @ pattern),
        Kip=np.asarray(Kpp[interior] @ pattern),
        Gamma=Gamma,
        n_dofs=4 * n,
    )


def saddle(r: Reduced, sigma: float = 0.0) -> sp.csc_matrix:
    """``[[K_ss - sigma M, K_si], [K_is, K_ii]]``: its Schur complement is ``H_ss - sigma M``."""
    return sp.bmat([[r.Ks - sigma * r.Ms, r.Ksi], [r.Ksi.T, r.Kii]], format="csc")


def input_matrix(r: Reduced, Kii_lu) -> np.ndarray:
    """``beta = -H_sp p = -(K_sp - K_si K_ii^-1 K_ip) p`` for the two patterns (eq. 4, 7)."""
    return -(r.Ksp - r.Ksi @ Kii_lu.solve(r.Kip))


def static_deflection(r: Reduced, lu) -> np.ndarray:
    """(2, 2) static gain of the full FE model: ``w = Gamma theta`` for unit u_x, u_y."""
    nq = r.Ks.shape[0]
    rhs = -np.vstack([r.Ksp, r.Kip])
    sol = lu.solve(rhs)
    return r.Gamma @ sol[:nq]


def eigenmodes(r: Reduced, lu, k: int, Kii_lu) -> tuple[np.ndarray, np.ndarray]:
    """Lowest ``k`` modes of eq. (9) with short-circuited electrodes (shift-invert, sigma = 0).

    ``OPinv x = (H_ss - sigma M)^-1 x`` comes from one saddle solve with right-hand side
    ``[x; 0]``; the saddle matrix is factorised once (the same factor as the static solve).
    """
    nq = r.Ks.shape[0]
    zeros = np.zeros(r.Kii.shape[0])

    def opinv(x):
        return lu.solve(np.concatenate([np.ravel(x), zeros]))[:nq]

    def hss(x):
        x = np.ravel(x)
        return r.Ks @ x - r.Ksi @ Kii_lu.solve(r.Ksi.T @ x)

    H = spla.LinearOperator((nq, nq), matvec=hss, dtype=float)
    OP = spla.LinearOperator((nq, nq), matvec=opinv, dtype=float)
    lam, phi = spla.eigsh(H, k=k, M=r.Ms, sigma=0.0, OPinv=OP, which="LM", tol=1e-12)
    order = np.argsort(lam)
    lam, phi = lam[order], phi[:, order]
    phi /= np.sqrt(np.einsum("ik,ik->k", phi, r.Ms @ phi))
    return lam, phi


def align_pairs(omega: np.ndarray, b: np.ndarray, phi: np.ndarray) -> None:
    """Rotate degenerate pairs in place so each member is excited by one input only (§3)."""
    k = 0
    while k < omega.size - 1:
        if abs(omega[k + 1] - omega[k]) <= DEGENERATE_RTOL * omega[k]:
            B = b[k:k + 2]
            col = B[:, 0] if np.linalg.norm(B[:, 0]) >= np.linalg.norm(B[:, 1]) else B[:, 1]
            nrm = np.linalg.norm(col)
            if nrm > 0:
                R = np.array([[col[0], col[1]], [-col[1], col[0]]]) / nrm
                if np.linalg.norm(B[:, 0]) < np.linalg.norm(B[:, 1]):
                    R = R[::-1]
                b[k:k + 2] = R @ B
                phi[:, k:k + 2] = phi[:, k:k + 2] @ R.T
            k += 2
        else:
            k += 1


def tag_axes(b: np.ndarray) -> tuple[str, ...]:
    """Tag each mode with the input that excites it: x, y, xy (both) or - (neither)."""
    ref = np.abs(b).max()
    tags = []
    for bx, by in np.abs(b):
        if max(bx, by) < 1e-6 * ref:
            tags.append("-")
        elif bx >= TAG_RATIO * by:
            tags.append("x")
        elif by >= TAG_RATIO * bx:
            tags.append("y")
        else:
            tags.append("xy")
    return tuple(tags)


def build_model(cfg: TubeConfig) -> ModalModel:
    """Build the modal model of a tube config (uncached; see :mod:`plant_sim.cache`)."""
    say = log.info
    t0 = time.perf_counter()
    r = reduce_system(cfg)
    t_asm = time.perf_counter() - t0
    nsad = r.Ks.shape[0] + r.Kii.shape[0]
    say(f"factorising saddle matrix ({nsad} DOFs, {r.Kii.shape[0]} condensed potentials)")
    lu = spla.splu(saddle(r))
    Kii_lu = spla.splu(r.Kii)
    gain_fe = static_deflection(r, lu)
    say(f"eigen-solve: {cfg.modes} modes, shift-invert")
    t1 = time.perf_counter()
    lam, phi = eigenmodes(r, lu, cfg.modes, Kii_lu)
    t_eig = time.perf_counter() - t1
    if np.any(lam <= 0):
        raise RuntimeError(f"non-positive eigenvalue {lam.min():g}: the tube is not constrained")
    omega = np.sqrt(lam)
    beta = input_matrix(r, Kii_lu)
    b = phi.T @ beta
    align_pairs(omega, b, phi)
    c = r.Gamma @ phi
    # sign convention: each mode's dominant input gain positive
    dom = np.argmax(np.abs(b), axis=1)
    s = np.sign(b[np.arange(b.shape[0]), dom])
    s[s == 0] = 1.0
    b *= s[:, None]
    c *= s[None, :]
    build_s = time.perf_counter() - t0
    meta = {
        "version": __version__,
        "dofs": int(r.n_dofs),
        "dofs_constrained": int(nsad),
        "assembly_s": t_asm,
        "eigen_s": t_eig,
        "build_s": build_s,
        "config": cfg.to_dict(),
        "source_config": cfg.source,
    }
    say(f"done in {build_s:.1f} s")
    model = ModalModel(omega, b, c, np.full(omega.size, cfg.damping), tag_axes(b), gain_fe, meta)
    return model.with_residual()  # the dropped modes' static compliance, d_static
