"""The model-inverse ILC law with a zero-phase Q filter, FFT-based over the whole frame.

The loop plays a feedforward ``u_ff`` and (with feedback) tracks a reference ``r``. The law
learns on the reference channel with a *consistent pair*: a learned reference
``δr`` and the feedforward that makes the learning model follow it, ``δu = P_l⁻¹ δr``, so the
tables played in frame ``k`` are ``r_k = r_0 + δr_k`` and ``u_k = u_0 + δu_k``. Per axis (SISO,
own-axis response ``P``, controller ``K`` with the loop's one-sample delay ``z⁻¹``) the output
answers ``δw = M δr`` with

    M = S (P / P_l + P z⁻¹ K),    S = 1 / (1 + P z⁻¹ K),

which is 1 when the plant is the learning model ``P_l`` — whereas ``u_ff → w`` alone has no DC
gain under the integrator and cannot be inverted. Without feedback (``K = 0``) ``M = P / P_l``.
The update (Bristow, Tharayil & Alleyne 2006; as inversion-based iterative control, Tien, Zou &
Devasia, IEEE TCST 13(6), 2005) is

    δr_{k+1} = Q (δr_k + γ e_k),    e_k = r_0 − w_k,

with ``γ`` the learning gain and ``Q`` zero-phase. Coupling is not modelled (the design model of
a symmetric tube has none); the repeated part of the coupling error is learned like any other
repeated error, axis by axis.

Frequency domain: every signal of the frame (``n`` samples, starting and ending at rest) is
*zero-padded* to ``m ≥ n + pad`` samples (a 5-smooth length), transformed, filtered per bin and
cut back to ``n``: the padding keeps the tails of the non-causal ``P_l⁻¹`` and ``Q`` from wrapping
from the end of the frame onto its start; zero is the natural extension of a frame at rest.

Robustness: the learning model may be off. ``Q`` is the Butterworth magnitude lowered, bin by
bin, to ``margin / ρ`` where ``ρ = max |1 − γ M|`` over the learning model's family with every
mode frequency scaled by ``1 + d``, ``|d| ≤ uncertainty`` (:func:`robust_q`): every member then
contracts by at least ``margin`` per frame where it is learned. The map, ``Q`` and ``P_l⁻¹`` come
from the learning model and the controller only, never from the plant.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from plant_sim.modal import ModalModel
from scanctl.learning.qfilter import butterworth_q, robust_q

__all__ = ["PAD_S", "FAMILY", "MARGIN", "IlcLaw", "fast_length", "build_law"]

PAD_S = 10e-3  # zero padding of at least 10 ms: the closed loop has settled well within it
FAMILY = 17  # members of the uncertainty family, d evenly over [-uncertainty, uncertainty]
MARGIN = 0.9  # contraction per frame every family member keeps where it is learned


def fast_length(n: int) -> int:
    """The smallest ``m >= n`` whose only prime factors are 2, 3 and 5 (a fast FFT length)."""
    m = max(int(n), 1)
    while True:
        k = m
        for p in (2, 3, 5):
            while k % p == 0:
                k //= p
        if k == 1:
            return m
        m += 1


@dataclass
class IlcLaw:
    """The precomputed law of one job: ``Q``, ``γ`` and ``P_l⁻¹`` on the bins of the padded frame.

    Attributes
    ----------
    n, m : samples of the frame, and of the padded frame.
    gain : the learning gain ``γ``.
    q : (F, 2) real, the robust Q per bin and axis.
    p_inv : (F, 2) complex, ``1 / P_l`` per bin and axis.
    rho : (F, 2) the worst ``|1 − γ M|`` of the family per bin (before Q).
    f_hz : (F,) the bins' frequencies.
    sp : (F, 2) complex, ``S P_l``: the closed loop from an error of the tube's input to the
        output (``P_l`` without feedback), for :meth:`timing_kick`.
    """

    n: int
    m: int
    gain: float
    q: np.ndarray
    p_inv: np.ndarray
    rho: np.ndarray
    f_hz: np.ndarray
    sp: np.ndarray | None = None

    def _fft(self, a: np.ndarray) -> np.ndarray:
        return np.fft.rfft(a, self.m, axis=0)  # zero-padded to m

    def _ifft(self, A: np.ndarray) -> np.ndarray:
        return np.fft.irfft(A, self.m, axis=0)[: self.n]

    def update(self, dr: np.ndarray, e: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``δr' = Q (δr + γ e)`` and its consistent feedforward ``δu' = P_l⁻¹ δr'``.

        Parameters
        ----------
        dr : (n, 2) the learned reference of the frame just played (m).
        e : (n, 2) its error against the planned reference, ``r_0 − w`` (m).
        """
        R = self.q * self._fft(dr + self.gain * e)
        return self._ifft(R), self._ifft(self.p_inv * R)

    def feedforward(self, dr: np.ndarray) -> np.ndarray:
        """``P_l⁻¹ δr``: the feedforward consistent with a learned reference (V)."""
        return self._ifft(self.p_inv * self._fft(dr))

    def timing_kick(self, u: np.ndarray, lateness: np.ndarray, Ts: float) -> np.ndarray:
        """(n, 2) the output a frame's lateness added (m), predicted by the learning model.

        A command that reaches the tube ``δ`` late leaves the one before it there ``δ`` longer:
        the input of a ZOH whose steps ``Δu_k`` act at ``t_k + δ_k`` instead of ``t_k`` differs
        from the planned one by ``−Δu_k`` over ``[t_k, t_k + δ_k)``, exactly (a stall included:
        each command it delays counts with its own ``δ``). Each is taken as a pulse of that area at
        sample ``k`` (``−Δu_k δ_k / Ts``), through ``S P_l``.

        Parameters
        ----------
        u : (n, 2) the commands the loop sent (commanded V).
        lateness : (n,) each tick's lateness (s; 0 in lockstep: no kick).
        Ts : the period (s).
        """
        n = min(len(u), self.n)
        du = np.diff(u[:n], axis=0, prepend=u[:1])
        a = np.zeros((self.n, 2))
        a[:n] = -du * (np.asarray(lateness[:n], float) / Ts)[:, None]
        return self._ifft(self.sp * self._fft(a))

    @property
    def learned_band_hz(self) -> dict[str, float]:
        """Per axis, the highest bin where Q is still ≥ 0.5."""
        out = {}
        for i, ax in enumerate("xy"):
            ok = np.nonzero(self.q[:, i] >= 0.5)[0]
            out[ax] = float(self.f_hz[ok[-1]]) if ok.size else 0.0
        return out


def _responses(model: ModalModel, Ts: float, z: np.ndarray) -> np.ndarray:
    """(F, 2) own-axis responses ``P(z)`` of both axes under ZOH, the residual ``D z⁻¹`` included
    (:func:`scanctl.feedback.tuning.axis_response`, one discretisation for both axes)."""
    from plant_sim.zoh import discretize

    d = discretize(model, Ts)
    P = np.zeros((z.size, 2), complex)
    for k in range(d.n_modes):
        A, B = d.Ad[k], d.Bd[k]
        h = (B[0] * z + (A[0, 1] * B[1] - A[1, 1] * B[0])) / (z * z - np.trace(A) * z + np.linalg.det(A))
        P += h[:, None] * (d.c[:, k] * d.b[k, :])[None, :]
    return P + np.diag(d.d)[None, :] / z[:, None]


def _blocks(A: np.ndarray) -> list[np.ndarray]:
    """The state indices of the independent blocks of ``A`` (connected components of its
    nonzero pattern): the integrator, the damping filter with its notch, each resonator."""
    n = A.shape[0]
    root = list(range(n))

    def find(i: int) -> int:
        while root[i] != i:
            root[i] = root[root[i]]
            i = root[i]
        return i

    for i, j in zip(*np.nonzero(A), strict=True):
        root[find(int(i))] = find(int(j))
    groups: dict[int, list[int]] = {}
    for i in range(n):
        groups.setdefault(find(i), []).append(i)
    return [np.array(g) for g in groups.values()]


def _controller(controller, Ts: float, z: np.ndarray) -> np.ndarray:
    """``K(z)`` of the controller (:func:`scanctl.feedback.tuning.controller_response`) as the sum
    over the independent blocks of its state matrix, ``D + Σ_b C_b (zI − A_b)⁻¹ B_b``: small
    solves per bin instead of one of the whole state."""
    from scanctl.feedback.laws import controller_ss

    A, B, C, D = controller_ss(controller, Ts)
    K = np.full(z.shape, complex(D))
    for idx in _blocks(A):
        Ab, Bb, Cb = A[np.ix_(idx, idx)], B[idx], C[idx]
        if not (np.any(Bb) and np.any(Cb)):
            continue
        M = z[:, None, None] * np.eye(idx.size) - Ab
        X = np.linalg.solve(M, np.broadcast_to(Bb[:, None], (z.size, idx.size, 1)))[..., 0]
        K += X @ Cb
    return K


def build_law(model: ModalModel, controller, Ts: float, n: int, *, gain: float, cutoff_hz: float,
              order: int, uncertainty: float, axes: tuple[bool, bool] = (True, True)) -> IlcLaw:
    """The law of a frame of ``n`` samples, from the learning model and the controller alone.

    Parameters
    ----------
    model : the learning model, input in commanded volts (the design model, or an identified one).
    controller : the :class:`scanctl.feedback.laws.ControllerSettings` that runs (fixed gains), or
        ``None`` without feedback.
    Ts : the period (s).
    n : samples of the frame.
    gain : the learning gain ``γ``.
    cutoff_hz, order : the Butterworth Q.
    uncertainty : the largest relative mode-frequency error of the learning model Q allows for.
    axes : the axes the controller runs on (the others learn as without feedback).
    """
    from scanctl.feedback.design import scaled_model

    m = fast_length(n + int(np.ceil(PAD_S / Ts)))
    f = np.fft.rfftfreq(m, Ts)
    # evaluated a hair off the bins: the integrator's pole sits at DC and the resonators' on the
    # raster's harmonics, which may be bins; K is huge there and M -> 1 either way
    fe = f + 1e-4 * f[1]
    z = np.exp(2j * np.pi * fe * Ts)
    kz = 0.0 if controller is None else (_controller(controller, Ts, z) / z)[:, None] * np.array(
        axes, float)[None, :]  # with the delay
    P_l = _responses(model, Ts, z)
    rho = np.zeros(P_l.shape)
    for d in np.linspace(-uncertainty, uncertainty, FAMILY if uncertainty > 0 else 1):
        P = _responses(scaled_model(model, d), Ts, z)
        M = (P / P_l + P * kz) / (1.0 + P * kz)
        rho = np.maximum(rho, np.abs(1.0 - gain * M))
    q = robust_q(np.repeat(butterworth_q(f, cutoff_hz, order)[:, None], 2, axis=1), rho, MARGIN)
    return IlcLaw(n, m, float(gain), q, 1.0 / P_l, rho, f, P_l / (1.0 + P_l * kz))
