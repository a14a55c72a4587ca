"""Coupling-aware feedforward: cancel the x↔y cross-coupling of the design model.

The paper's plan inverts each axis as a SISO system (eq. 11–13) and leaves the cross terms
``G_xy``, ``G_yx`` of the modal model to the feedback (its small nominal deviations, §4, come
from them). With ``planner.coupling: true`` the SISO table ``u_0`` is corrected by a stable
inversion of the full 2×2 sampled system over the finite table (Bayo, J. Robot. Syst. 4:63,
1987; Devasia, Chen & Paden, IEEE TAC 41:930, 1996, the non-causal inverse that stays bounded
for non-minimum-phase zeros; on tube scanners: Tien, Zou & Devasia, IEEE TCST 13:921, 2005):

    r_i = w_ref - G u_i,      u_{i+1} = u_i + G^-1 r_i,

with ``G`` the exact ZOH response of the design model (:func:`sampled_response`, the plant
chain's own arithmetic: modes, residual compliance, one sample of delay) and ``G^-1`` applied per
frequency bin of the zero-padded table (Tikhonov-regularised where ``G`` is near singular, far
above the modes the plan excites, or at a transmission zero). ``r`` is the model's own
coupling response: tens of dB below the motion, so the correction is small and two passes
leave the truncation of the non-causal inverse at the ends far below the sensor noise (on an
exact model; an identified one leaves its own misfit, ~2 nm on the paper raster).
"""

from __future__ import annotations

import numpy as np

from plant_sim.modal import ModalModel
from plant_sim.zoh import discretize, simulate

__all__ = ["REGULARISATION", "sampled_response", "coupling_correction"]

REGULARISATION = 0.03  # of the bin's larger singular value


def sampled_response(model: ModalModel, Ts: float, n: int) -> np.ndarray:
    """(n // 2 + 1, 2, 2) ``G(e^{j 2π k / n})``, the exact response of ``w[n]`` to ``u`` held
    over the period before it (:func:`plant_sim.zoh.simulate`'s convention), at the rfft bins."""
    d = discretize(model, Ts)
    zi = np.exp(-2j * np.pi * np.arange(n // 2 + 1) / n)  # z^-1
    G = np.zeros((zi.size, 2, 2), complex)
    for k in range(d.n_modes):
        A, B = d.Ad[k], d.Bd[k]
        num = B[0] * zi + (A[0, 1] * B[1] - A[1, 1] * B[0]) * zi**2
        den = 1.0 - np.trace(A) * zi + np.linalg.det(A) * zi**2
        G += (num / den)[:, None, None] * np.outer(d.c[:, k], d.b[k])[None]
    return G + d.d[None] * zi[:, None, None]


def coupling_correction(model: ModalModel, Ts: float, u0: np.ndarray, w_ref: np.ndarray,
                        passes: int = 2, pad_s: float = 0.25) -> tuple[np.ndarray, dict]:
    """The table ``u`` (N, 2) whose response on ``model`` is ``w_ref``, starting from ``u0``.

    Parameters
    ----------
    model : the design model (tube volts in, m out).
    Ts : the period (s).
    u0 : (N, 2) the SISO plan (V).
    w_ref : (N, 2) the reference it plans for (m).
    passes : correction passes.
    pad_s : zeros after the table (and, by the circular transform, before it) for the
        non-causal inverse to decay in (s); a quarter second is ≈ 6 decay times of an 850 Hz
        mode with ζ = 0.005.

    Returns
    -------
    u : (N, 2) the corrected table.
    info : RMS residual ``w_ref - G u`` (m, per axis) before and after, and the largest change
        of ``u`` (V).
    """
    N = u0.shape[0]
    n = int(2 ** np.ceil(np.log2(N + 2 * int(pad_s / Ts) + 1)))
    G = sampled_response(model, Ts, n)
    GH = np.conj(np.swapaxes(G, 1, 2))
    gram = GH @ G
    # Tikhonov, relative per bin: a direction whose gain is below REGULARISATION of the other's
    # is not inverted at full strength. A lightly damped transmission zero (where the modes'
    # roll-off and the residual compliance cancel, ~10 kHz in an identified model) would
    # otherwise ring through the whole padded table.
    smax2 = np.linalg.norm(G, 2, axis=(1, 2)) ** 2
    lam = (REGULARISATION**2 * smax2)[:, None, None]
    inv = np.linalg.solve(gram + lam * np.eye(2), GH)
    u = np.array(u0, float)
    r = w_ref - simulate(model, u, Ts)
    before = np.sqrt(np.mean(r**2, axis=0))
    for _ in range(passes):
        R = np.fft.rfft(r, n, axis=0)
        du = np.fft.irfft(np.einsum("fij,fj->fi", inv, R), n, axis=0)
        u = u + du[:N]
        r = w_ref - simulate(model, u, Ts)
    after = np.sqrt(np.mean(r**2, axis=0))
    info = {"residual_rms_m_before": before.tolist(), "residual_rms_m_after": after.tolist(),
            "du_max_v": float(np.abs(u - u0).max())}
    return u, info
