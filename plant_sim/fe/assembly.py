"""Batched assembly of the piezoelectric FE blocks of eq. (1).

Element matrices are formed for many elements at once with numpy matmul on scikit-fem's
shape functions and quadrature (about 8x faster than scikit-fem's form assembly for Hex2,
and identical), then scattered into sparse matrices.

With the Voigt strain ``S = B u`` and ``E = -grad(phi)``, the weak form of
``T = c^E S - e E``, ``D = e S + eps^S E`` gives the symmetric blocks

* ``K_uu  = int B^T c^E B``,
* ``K_uphi = int B^T e^T grad N``,
* ``K_phiphi = -int grad N^T eps^S grad N``,
* ``M = int rho N N`` (per displacement component).

Displacement DOF ``3 n + c`` is component c of node n; potential DOF ``n`` is node n.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from skfem import Basis, ElementHex2

from plant_sim.fe.material import rotated_voigt
from plant_sim.fe.mesh import TubeMesh

__all__ = ["FEBlocks", "strain_matrix", "assemble"]



@dataclass
class FEBlocks:
    K_uu: sp.csr_matrix
    K_up: sp.csr_matrix
    K_pp: sp.csr_matrix
    M: sp.csr_matrix
    basis: Basis


def strain_matrix(G: np.ndarray) -> np.ndarray:
    """Voigt strain-displacement matrices.

    Parameters
    ----------
    G : (..., 3, n) array of shape-function gradients.

    Returns
    -------
    (..., 6, 3n) array ``B`` with ``S = B u`` and u ordered ``(u_x, u_y, u_z)`` per node;
    shear rows are engineering strains (yz, xz, xy).
    """
    gx, gy, gz = G[..., 0, :], G[..., 1, :], G[..., 2, :]
    n = G.shape[-1]
    B = np.zeros(G.shape[:-2] + (6, n, 3))
    B[..., 0, :, 0] = gx
    B[..., 1, :, 1] = gy
    B[..., 2, :, 2] = gz
    B[..., 3, :, 1], B[..., 3, :, 2] = gz, gy
    B[..., 4, :, 0], B[..., 4, :, 2] = gz, gx
    B[..., 5, :, 0], B[..., 5, :, 1] = gy, gx
    return B.reshape(G.shape[:-2] + (6, 3 * n))


def _scatter(blocks: list[np.ndarray], rows: np.ndarray, cols: np.ndarray, shape) -> sp.csr_matrix:
    data = np.concatenate([b.ravel() for b in blocks])
    r = np.broadcast_to(rows[:, :, None], rows.shape + (cols.shape[1],)).ravel()
    c = np.broadcast_to(cols[:, None, :], (cols.shape[0], rows.shape[1], cols.shape[1])).ravel()
    return sp.coo_matrix((data, (r, c)), shape=shape).tocsr()


def assemble(tm: TubeMesh, material: dict[str, float], poling_sign: float, quad_order: int = 4,
             chunk: int = 48, progress=None) -> FEBlocks:
    """Assemble ``K_uu``, ``K_uphi``, ``K_phiphi`` and ``M`` for the tube wall."""
    basis = Basis(tm.mesh, ElementHex2(), intorder=quad_order)
    n_nodes = basis.N
    edofs = basis.element_dofs.T  # (n_elem, 27)
    n_elem = edofs.shape[0]
    G = np.stack([basis.basis[i][0].grad for i in range(27)], axis=-1)  # (3, e, q, 27)
    G = np.moveaxis(G, 0, 2)  # (e, q, 3, 27)
    N = np.stack([basis.basis[i][0].value for i in range(27)], axis=-1)  # (e, q, 27)
    w = basis.dx  # (e, q)
    xq = basis.global_coordinates().value  # (3, e, q)
    theta = np.arctan2(xq[1], xq[0])
    C, E, EPS = rotated_voigt(material, theta, poling_sign)
    rho = material["density"]

    udofs = (3 * edofs[:, :, None] + np.arange(3)).reshape(n_elem, 81)
    Kuu, Kup, Kpp, Mu = [], [], [], []
    nq = w.shape[1]
    for lo in range(0, n_elem, chunk):
        sl = slice(lo, min(lo + chunk, n_elem))
        e = sl.stop - sl.start
        g, ww = G[sl], w[sl][:, :, None, None]
        B = strain_matrix(g)  # (e, q, 6, 81)
        CB = (C[sl] * ww) @ B
        Kuu.append(B.reshape(e, nq * 6, 81).transpose(0, 2, 1) @ CB.reshape(e, nq * 6, 81))
        EtG = np.swapaxes(E[sl], -1, -2) @ g * ww  # (e, q, 6, 27)
        Kup.append(B.reshape(e, nq * 6, 81).transpose(0, 2, 1) @ EtG.reshape(e, nq * 6, 27))
        epsG = (EPS[sl] * ww) @ g  # (e, q, 3, 27)
        Kpp.append(-(g.reshape(e, nq * 3, 27).transpose(0, 2, 1) @ epsG.reshape(e, nq * 3, 27)))
        n = N[sl]
        m = np.einsum("eqa,eqb,eq->eab", n, n, w[sl]) * rho
        Me = np.zeros((e, 27, 3, 27, 3))
        for c in range(3):
            Me[:, :, c, :, c] = m
        Mu.append(Me.reshape(e, 81, 81))
        if progress:
            progress(sl.stop / n_elem)
    nu = 3 * n_nodes
    return FEBlocks(
        K_uu=_scatter(Kuu, udofs, udofs, (nu, nu)),
        K_up=_scatter(Kup, udofs, edofs, (nu, n_nodes)),
        K_pp=_scatter(Kpp, edofs, edofs, (n_nodes, n_nodes)),
        M=_scatter(Mu, udofs, udofs, (nu, nu)),
        basis=basis,
    )
