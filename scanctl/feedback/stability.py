"""Closed-loop check of the discrete loop before a job runs (paper Fig. 3, §4).

The closed loop is the design model under ZOH, the controllers of :mod:`scanctl.feedback.laws`
on both axes, and the one-sample computational delay; it is stable iff the spectral radius
of its state matrix is below 1. Its eigenvalues are those of the diagonal blocks of its block
triangular form (the strongly connected components of its graph: both axes apart on a tube
that does not couple them), entries below 1e-12 of their row's largest left out (a −240 dB
coupling moves no pole measurably).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from plant_sim.chain import ModalPlant
from plant_sim.modal import ModalModel
from plant_sim.schema import ConfigError
from scanctl.config.controller import ControllerSettings
from scanctl.feedback.laws import controller_ss

__all__ = ["LoopCheck", "closed_loop", "closed_loop_matrix", "eigenvalues", "check_loop", "describe_damping",
           "require_stable"]


@dataclass
class LoopCheck:
    spectral_radius: float
    stable: bool
    first_mode_damping: float  # damping ratio of the closed-loop pole nearest the first bending mode


def closed_loop(A_p: np.ndarray, B_p: np.ndarray, C_p: np.ndarray, s: ControllerSettings,
                Ts: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The discrete 2dof loop ``x+ = A x + B [u_ff; w_ref]``, ``w = C x`` around the plant
    ``s+ = A_p s + B_p u``, ``w = C_p s``: plant (2n) + per axis [controller states
    (:func:`controller_ss`), delayed output]."""
    n2 = A_p.shape[0]
    Ak, Bk, Ck, Dk = controller_ss(s, Ts)
    nc = Ak.shape[0] + 1
    N = n2 + 2 * nc
    A = np.zeros((N, N))
    B = np.zeros((N, 4))  # inputs [u_ff_x, u_ff_y, w_ref_x, w_ref_y]
    A[:n2, :n2] = A_p
    B[:n2, :2] = B_p
    for ax in range(2):
        o = n2 + nc * ax
        k, i_d = slice(o, o + nc - 1), o + nc - 1
        A[:n2, i_d] = B_p[:, ax]  # the plant gets the delayed output
        # the controller sees e = w_ref - C_p s
        A[k, k] = Ak
        A[k, :n2] = -np.outer(Bk, C_p[ax])
        B[k, 2 + ax] = Bk
        A[i_d, k] = Ck
        A[i_d, :n2] = -Dk * C_p[ax]
        B[i_d, 2 + ax] = Dk
    C = np.zeros((2, N))
    C[:, :n2] = C_p
    return A, B, C


def closed_loop_matrix(model: ModalModel, s: ControllerSettings, Ts: float) -> np.ndarray:
    """State matrix of :func:`closed_loop` around the model under ZOH."""
    p = ModalPlant(model, Ts)
    return closed_loop(p.A, p.B, p.C, s, Ts)[0]


def eigenvalues(A: np.ndarray) -> np.ndarray:
    """All eigenvalues of ``A``, block by block of its block triangular form (see the module docstring).

    Parameters
    ----------
    A : a square matrix.
    """
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import connected_components

    scale = np.abs(A).max(axis=1, keepdims=True)
    pattern = np.abs(A) > 1e-12 * np.where(scale > 0, scale, 1.0)
    n, label = connected_components(csr_matrix(pattern), directed=True, connection="strong")
    if n == 1:
        return np.linalg.eigvals(A)
    out = [np.linalg.eigvals(A[np.ix_(idx, idx)]) for idx in (np.flatnonzero(label == k) for k in range(n))]
    return np.concatenate(out)


def check_loop(model: ModalModel, s: ControllerSettings, Ts: float) -> LoopCheck:
    """The discrete closed loop of both axes on ``model`` (ZOH, one-sample delay, controller
    ``s`` at period ``Ts``): its spectral radius and the damping it gives the first mode."""
    A = closed_loop_matrix(model, s, Ts)
    if s.ki == 0.0:  # an unused integrator is a pole at 1 outside the loop: leave it out
        n2 = ModalPlant(model, Ts).n2
        nc = (A.shape[0] - n2) // 2
        keep = np.setdiff1d(np.arange(A.shape[0]), [n2, n2 + nc])
        A = A[np.ix_(keep, keep)]
    lam = eigenvalues(A)
    rho = float(np.max(np.abs(lam)))
    lam = lam[np.abs(lam) > 1e-12]  # pure delays sit at z = 0
    sl = np.log(lam.astype(complex)) / Ts
    near = sl[np.argmin(np.abs(np.abs(sl) - model.omega_rad_s[0]) + 1e9 * (sl.imag <= 0))]
    zeta = float(-near.real / abs(near))
    return LoopCheck(rho, rho < 1.0 - 1e-12, zeta)


def describe_damping(s: ControllerSettings) -> str:
    notch = f", notch at {s.notch.freq_hz:g} Hz" if s.notch.freq_hz > 0 else ""
    if s.damping == "ppf":
        return f"ppf gain {s.ppf.gain:g} V/m at {s.ppf.freq_hz:g} Hz{notch}"
    if s.damping == "velocity":
        return f"velocity gain {s.velocity.gain:g} V s/m, roll-off {s.velocity.cutoff_hz:g} Hz{notch}"
    return "none"


def require_stable(model: ModalModel, s: ControllerSettings, Ts: float) -> LoopCheck:
    """Raise a :class:`ConfigError` naming the gains when the discrete loop is unstable."""
    chk = check_loop(model, s, Ts)
    if not chk.stable:
        raise ConfigError(
            "controller",
            f"closed loop unstable at {1 / Ts:g} Hz: spectral radius {chk.spectral_radius:.6f} >= 1 "
            f"(kp {s.kp:g} V/m, ki {s.ki:g} V/(m s), damping {describe_damping(s)}); "
            f"`scanctl tune` designs stable gains",
        )
    return chk
