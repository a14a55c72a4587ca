"""Structured quadratic hexahedral mesh of a (possibly eccentric) piezo tube wall.

Elements are laid out in parameter space (s through the wall, theta around, z along the
axis) and every node, vertex or mid-side, is placed by the exact map onto the cylinders,
so curved walls are represented to second order.  Element boundaries in theta fall on
the edges of the electrode gaps, so each outer node is either on an electrode or in a gap.

Two frames: the lab (sensor) frame, in which theta, the bore offset and the output are
given, and the electrode pattern, which may be rotated against it
(``Tube.electrode_rotation_deg``) and have single quadrants shifted
(``Tube.quadrant_offsets_deg``). The theta element edges follow the electrodes; the wall map
(:func:`wall_point`) stays in the lab frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from skfem import ElementHex1, ElementHex2, MeshHex1, MeshHex2
from skfem.assembly import Dofs

from plant_sim.fe.tube_config import QUADRANTS, Mesh, Tube

__all__ = ["QUADRANT_CENTRES", "TubeMesh", "theta_vertices", "wall_point", "build_tube_mesh"]

QUADRANT_CENTRES = {"x+": 0.0, "y+": 0.5 * np.pi, "x-": np.pi, "y-": 1.5 * np.pi}  # nominal


@dataclass
class TubeMesh:
    mesh: MeshHex2
    s: np.ndarray  # (n_nodes,) wall coordinate, 0 = inner, 1 = outer
    theta: np.ndarray  # (n_nodes,) angle in [-pi, pi)
    z: np.ndarray  # (n_nodes,)
    gap_rad: float
    length: float
    centres: dict[str, float] = field(default_factory=lambda: dict(QUADRANT_CENTRES))  # lab frame, rad

    @property
    def n_nodes(self) -> int:
        return self.s.size

    def inner(self) -> np.ndarray:
        return np.flatnonzero(self.s < 1e-12)

    def outer(self) -> np.ndarray:
        return np.flatnonzero(self.s > 1 - 1e-12)

    def base(self) -> np.ndarray:
        return np.flatnonzero(self.z < 1e-12 * self.length)

    def top(self) -> np.ndarray:
        return np.flatnonzero(self.z > self.length * (1 - 1e-12))

    def electrode(self, name: str) -> np.ndarray:
        """Outer-surface nodes on quadrant electrode ``name`` (x+, y+, x-, y-)."""
        centre = self.centres[name]
        d = np.angle(np.exp(1j * (self.theta - centre)))
        half = 0.25 * np.pi - 0.5 * self.gap_rad
        outer = self.s > 1 - 1e-12
        return np.flatnonzero(outer & (np.abs(d) <= half + 1e-9))


def theta_vertices(n_theta: int, gap_rad: float, centres: dict[str, float] | None = None) -> np.ndarray:
    """Element edges in theta: per quadrant, n_theta/4 - 1 electrode elements and one gap.

    Parameters
    ----------
    n_theta : int
        Elements around, a multiple of 4.
    gap_rad : float
        Nominal gap width (rad); every electrode spans ``pi/2 - gap_rad``.
    centres : dict, optional
        Lab-frame centre angle (rad) of x+, y+, x-, y- (:meth:`Tube.electrode_centres`); nominal
        (0, pi/2, pi, 3 pi/2) if not given. A shifted quadrant keeps its width, so the gaps on
        either side of it change (the config check keeps them > 0).

    Returns
    -------
    (n_theta,) increasing angles; the element after each electrode run is its gap, the last
    one closing at ``edges[0] + 2 pi``.
    """
    c = centres or QUADRANT_CENTRES
    n_e = n_theta // 4 - 1
    half = 0.25 * np.pi - 0.5 * gap_rad
    edges = []
    for name in QUADRANTS:
        edges.extend(c[name] - half + (2 * half / n_e) * np.arange(n_e + 1))
    edges = np.array(edges)
    if np.any(np.diff(np.append(edges, edges[0] + 2 * np.pi)) <= 0):
        raise ValueError("electrode quadrants overlap: every gap must stay > 0")
    return edges


def wall_point(tube: Tube, s: np.ndarray, theta: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Physical position of parameter point (s, theta, z): inner bore centred on the offset."""
    ex, ey = tube.eccentricity
    c, sn = np.cos(theta), np.sin(theta)
    x = (1 - s) * (ex + tube.r_in * c) + s * tube.r_out * c
    y = (1 - s) * (ey + tube.r_in * sn) + s * tube.r_out * sn
    return np.stack([x, y, z])


def build_tube_mesh(tube: Tube, cfg: Mesh) -> TubeMesh:
    nt, nr, nz = cfg.n_theta, cfg.n_r, cfg.n_z
    gap = np.deg2rad(tube.electrode_gap_deg)
    centres = tube.electrode_centres()
    th = theta_vertices(nt, gap, centres)
    th_next = np.append(th[1:], th[0] + 2 * np.pi)
    s = np.linspace(0.0, 1.0, nr + 1)
    z = tube.length * np.linspace(0.0, 1.0, nz + 1) ** cfg.grading

    def vid(i, j, k):
        return (i % nt) * (nr + 1) * (nz + 1) + j * (nz + 1) + k

    I, J, K = np.meshgrid(np.arange(nt), np.arange(nr), np.arange(nz), indexing="ij")
    I, J, K = I.ravel(), J.ravel(), K.ravel()
    ref = ElementHex1.doflocs.astype(int)  # local vertex -> reference (a0, a1, a2) = (s, theta, z)
    t = np.array([vid(I + a[1], J + a[0], K + a[2]) for a in ref], dtype=np.int64)

    Iv, Jv, Kv = np.meshgrid(np.arange(nt), np.arange(nr + 1), np.arange(nz + 1), indexing="ij")
    pv = wall_point(tube, s[Jv.ravel()], th[Iv.ravel()], z[Kv.ravel()])
    lin = MeshHex1(pv, t)

    dofs = Dofs(lin, ElementHex2())
    edofs = dofs.element_dofs  # (27, n_elem)
    xi = ElementHex2.doflocs  # (27, 3) reference coordinates
    ps = s[J] + xi[:, [0]] * (s[J + 1] - s[J])
    pt = th[I] + xi[:, [1]] * (th_next[I] - th[I])
    pz = z[K] + xi[:, [2]] * (z[K + 1] - z[K])
    n = dofs.N
    S, T, Z = np.zeros(n), np.zeros(n), np.zeros(n)
    S[edofs], T[edofs], Z[edofs] = ps, pt, pz
    T = np.angle(np.exp(1j * T))
    doflocs = wall_point(tube, S, T, Z)
    mesh = MeshHex2(doflocs, t)
    return TubeMesh(mesh, S, T, Z, gap, tube.length, centres)
