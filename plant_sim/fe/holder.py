"""Rigid sample holder: ties the top face of the tube to one rigid body with 6 DOFs.

A lumped mass smeared over a flexible top face adds a spurious ovalising mode pair, so the
holder is modelled as a stiff body: every top-face node moves as
``u = u_c + omega x (p - c)`` with ``c`` the centre of the top face.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from plant_sim.fe.tube_config import Holder, Tube

__all__ = ["rigid_tie", "skew", "cylinder_inertia", "rigid_mass_matrix", "sample_point_output",
           "structural_map"]



def rigid_tie(points: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """(3 n, 6) map from rigid DOFs (u_c, omega) to displacements of ``points`` (3, n)."""
    d = points - centre[:, None]
    n = points.shape[1]
    T = np.zeros((n, 3, 6))
    T[:, 0, 0] = T[:, 1, 1] = T[:, 2, 2] = 1.0
    # omega x d = (wy dz - wz dy, wz dx - wx dz, wx dy - wy dx)
    T[:, 0, 4], T[:, 0, 5] = d[2], -d[1]
    T[:, 1, 3], T[:, 1, 5] = -d[2], d[0]
    T[:, 2, 3], T[:, 2, 4] = d[1], -d[0]
    return T.reshape(3 * n, 6)


def skew(r: np.ndarray) -> np.ndarray:
    return np.array([[0, -r[2], r[1]], [r[2], 0, -r[0]], [-r[1], r[0], 0]])


def cylinder_inertia(mass: float, radius: float, height: float) -> np.ndarray:
    """Inertia tensor of a solid cylinder (axis z) about its centre of mass."""
    jxx = mass * (3 * radius**2 + height**2) / 12.0
    return np.diag([jxx, jxx, 0.5 * mass * radius**2])


def rigid_mass_matrix(holder: Holder, tube: Tube) -> np.ndarray:
    """6x6 mass matrix of holder + sample about the top-face centre (eq. for a rigid body).

    ``M = [[m I, -m [r]x], [m [r]x, J_c]]`` with r the offset of the centre of mass and
    ``J_c = sum(J_cm + m (|r|^2 I - r r^T))`` about the top-face centre.
    """
    radius = 0.5 * (holder.diameter or tube.outer_diameter)
    bodies = [
        (holder.mass, holder.height, 0.5 * holder.height),
        (holder.sample_mass, holder.sample_height, holder.height + 0.5 * holder.sample_height),
    ]
    M = np.zeros((6, 6))
    for m, h, zc in bodies:
        if m == 0.0:
            continue
        r = np.array([0.0, 0.0, zc])
        Jc = cylinder_inertia(m, radius, h) + m * (r @ r * np.eye(3) - np.outer(r, r))
        M[:3, :3] += m * np.eye(3)
        M[:3, 3:] += -m * skew(r)
        M[3:, :3] += m * skew(r)
        M[3:, 3:] += Jc
    return M


def sample_point_output(holder: Holder) -> np.ndarray:
    """(2, 6) output rows: lateral displacement of the sample top on the axis."""
    h = holder.height + holder.sample_height
    G = np.zeros((2, 6))
    G[0, 0], G[0, 4] = 1.0, h  # w_x = u_cx + omega_y h
    G[1, 1], G[1, 3] = 1.0, -h  # w_y = u_cy - omega_x h
    return G


def structural_map(n_nodes: int, fixed: np.ndarray, tied: np.ndarray, tie: np.ndarray | None
                   ) -> tuple[sp.csr_matrix, np.ndarray]:
    """Map ``T`` from structural DOFs to all nodal displacements: ``u = T q``.

    ``q`` holds the displacements of the nodes neither fixed nor tied, then (if ``tie`` is
    given) the 6 rigid DOFs. Returns T and the node-DOF indices kept free.
    """
    dof = np.arange(3 * n_nodes).reshape(n_nodes, 3)
    blocked = np.zeros(3 * n_nodes, bool)
    blocked[dof[fixed].ravel()] = True
    if tie is not None:
        blocked[dof[tied].ravel()] = True
    free = np.flatnonzero(~blocked)
    n_q = free.size + (6 if tie is not None else 0)
    rows = [free]
    cols = [np.arange(free.size)]
    vals = [np.ones(free.size)]
    if tie is not None:
        r = np.repeat(dof[tied].ravel(), 6)
        c = np.tile(np.arange(free.size, free.size + 6), tied.size * 3)
        rows.append(r)
        cols.append(c)
        vals.append(tie.ravel())
    T = sp.coo_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
        shape=(3 * n_nodes, n_q),
    ).tocsr()
    T.eliminate_zeros()
    return T, free
