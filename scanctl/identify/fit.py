"""A modal model fitted to a measured 2×2 FRF, exact under ZOH, by variable projection.

The sampled response of the modal model (the plant chain's own arithmetic, :mod:`plant_sim.zoh`)
is, per mode ``k`` with natural frequency ``ω_k`` and damping ``ζ_k``,

    G(z) = Σ_k R_k φ_k(z) + D z⁻¹,
    φ_k(z) = (B_0 z⁻¹ + (A_01 B_1 - A_11 B_0) z⁻²) / (1 - tr A z⁻¹ + det A z⁻²),

with ``(A, B)`` the exact ZOH step of a unit mode, ``R_k = c_k b_kᵀ`` its 2×2 residue and ``D``
the residual compliance. For given ``(ω, ζ)`` the FRF is linear in ``R_k`` and ``D``; they are
eliminated by weighted linear least squares and only ``(ω, ζ)`` are searched, by nonlinear least
squares (variable projection: Golub & Pereyra, SIAM J. Numer. Anal. 10:413, 1973; in modal
analysis the same split as the rational-fraction and vector-fitting methods, Richardson &
Formenti 1982, Gustavsen & Semlyen 1999). Each entry of each bin is weighted by ``1 / σ``, its
measured standard deviation (:func:`weights`): the maximum-likelihood estimate under Gaussian
noise (Pintelon & Schoukens 2012, ch. 9), so the noisy bins above the modes do not steer the
modes, and the −30 dB coupling counts by what is known of it. Each residue is rank one
(a real mode is excited by ``b_k`` and seen through ``c_k``), which splits and orients the pairs.

The start is the design model's modes in band, each cluster moved to the measured resonance
near it (:func:`_peak`): the FE model says which modes there are, the measurement where they are.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from plant_sim.modal import ModalModel
from plant_sim.schema import ConfigError
from scanctl.identify.frf import Frf

log = logging.getLogger(__name__)

__all__ = ["ModalFit", "ALIASED", "SPLITS", "ROTATIONS", "STOP_MISFIT", "mode_basis", "weights", "misfit",
           "alias", "fit_modal_model"]


@dataclass(frozen=True)
class ModalFit:
    """The fitted model and how well it fits.

    Attributes
    ----------
    model : the identified ModalModel (input: tube volts; output: m).
    fit_error : weighted RMS misfit relative to the weighted data (dimensionless).
    used_bins : how many FRF bins the fit used.
    misfit : the weighted misfit against the measured noise, ``sqrt(mean |H - Ĥ|² / σ²)`` over every
        entry of every bin (1: at the noise; NaN without a measured noise).
    f_ci_rel : (n,) 95 % confidence half-width of each mode's frequency, relative.
    zeta_ci_rel : (n,) the same of each mode's damping.
    gain_ci_rel : (2,) 95 % confidence half-width of the static gains ``G_xx``, ``G_yy``, relative.
    """

    model: ModalModel
    fit_error: float
    used_bins: int
    misfit: float = float("nan")
    f_ci_rel: np.ndarray | None = None
    zeta_ci_rel: np.ndarray | None = None
    gain_ci_rel: np.ndarray | None = None


def _zoh_step(omega: np.ndarray, zeta: np.ndarray, Ts: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact ZOH step of unit modes (vectorised, underdamped): ``A`` (n, 2, 2) and ``B`` (n, 2),
    the closed form of :func:`plant_sim.zoh.discretize`'s matrix exponential."""
    sig = zeta * omega
    wd = omega * np.sqrt(1.0 - zeta**2)
    e = np.exp(-sig * Ts)
    c, s = np.cos(wd * Ts), np.sin(wd * Ts)
    A = np.empty((omega.size, 2, 2))
    A[:, 0, 0] = e * (c + sig / wd * s)
    A[:, 0, 1] = e * s / wd
    A[:, 1, 0] = -e * omega**2 / wd * s
    A[:, 1, 1] = e * (c - sig / wd * s)
    B = np.stack([(1.0 - A[:, 0, 0]) / omega**2, A[:, 0, 1]], axis=1)
    return A, B


def mode_basis(omega: np.ndarray, zeta: np.ndarray, Ts: float, f_hz: np.ndarray) -> np.ndarray:
    """(F, n + 1): ``φ_k`` of each unit mode at ``f_hz`` under ZOH, and ``z⁻¹`` for ``D``."""
    zi = np.exp(-2j * np.pi * np.asarray(f_hz) * Ts)[:, None]
    A, B = _zoh_step(np.asarray(omega, float), np.asarray(zeta, float), Ts)
    num = B[:, 0] * zi + (A[:, 0, 1] * B[:, 1] - A[:, 1, 1] * B[:, 0]) * zi**2
    den = 1.0 - (A[:, 0, 0] + A[:, 1, 1]) * zi + (A[:, 0, 0] * A[:, 1, 1] - A[:, 0, 1] * A[:, 1, 0]) * zi**2
    return np.hstack([num / den, zi])


def weights(frf: Frf, inband: np.ndarray, window: int = 31, floor: float = 1e-5) -> np.ndarray:
    """(F, 2, 2) weight of each FRF entry: ``1 / σ``, the maximum-likelihood weight of
    independent Gaussian errors (Pintelon & Schoukens 2012, ch. 9).

    ``σ`` is the measured spread of each entry smoothed by a running median over ``window``
    bins (the estimate of one bin from a few periods is itself noisy: a weight must not follow it),
    floored at ``floor`` × the direct term of its column, which is the relative weighting of
    noise-free data. Without a measured spread the weights are relative: ``1 / |H_jj|``.

    Parameters
    ----------
    frf : the measured FRF.
    inband : (F,) the bins used.
    window : bins of the running median.
    floor : the relative error below which no entry is trusted.
    """
    H = frf.H[inband]
    direct = np.abs(np.stack([H[:, 0, 0], H[:, 1, 1]], axis=1))[:, None, :]  # (F, 1, 2): column j
    if frf.sigma is None:
        return np.broadcast_to(1.0 / np.maximum(direct, 1e-300), H.shape).copy()
    sig = frf.sigma[inband]
    half = window // 2
    padded = np.pad(sig, ((half, half), (0, 0), (0, 0)), mode="edge")
    smooth = np.median(np.lib.stride_tricks.sliding_window_view(padded, window, axis=0), axis=-1)
    return 1.0 / np.maximum(np.sqrt(smooth**2 + (floor * direct) ** 2), 1e-300)


def _design(phi: np.ndarray, th: np.ndarray, ps: np.ndarray, wt: np.ndarray,
            extra: np.ndarray | None) -> np.ndarray:
    """The real design matrix of the rank-one residues ``a_k [cos ψ, sin ψ]ᵀ[cos θ, sin θ]`` and of
    ``D`` (and of a real background per entry), for the four entries stacked, weighted."""
    n, F = th.size, phi.shape[0]
    out_dir = np.stack([np.cos(ps), np.sin(ps)])  # (2, n): c_k directions
    in_dir = np.stack([np.cos(th), np.sin(th)])  # (2, n): b_k directions
    ne = 0 if extra is None else extra.shape[1]
    blocks = []
    for i in range(2):
        for j in range(2):
            cols = phi[:, :n] * (out_dir[i] * in_dir[j])[None, :]
            dcol = np.zeros((F, 4), complex)
            dcol[:, 2 * i + j] = phi[:, n]
            ecol = np.zeros((F, 4 * ne), complex)
            if ne:
                ecol[:, (2 * i + j) * ne:(2 * i + j + 1) * ne] = extra
            M = np.hstack([cols, dcol, ecol]) * wt[:, i, j, None]
            blocks.append(np.vstack([M.real, M.imag]))
    return np.vstack(blocks)


def _lsq(M: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Least squares by the normal equations of the column-scaled matrix (a few columns, many
    rows: ~5x faster than an SVD; the scaling keeps them well conditioned)."""
    s = np.sqrt(np.einsum("ij,ij->j", M, M))
    s[s == 0] = 1.0
    Ms = M / s
    A = Ms.T @ Ms
    A[np.diag_indices_from(A)] += 1e-12 * np.trace(A) / A.shape[0]
    return np.linalg.solve(A, Ms.T @ y) / s


def _target(H: np.ndarray, wt: np.ndarray) -> np.ndarray:
    parts = []
    for i in range(2):
        for j in range(2):
            b = H[:, i, j] * wt[:, i, j]
            parts.append(np.concatenate([b.real, b.imag]))
    return np.concatenate(parts)


def _solve(f: np.ndarray, H: np.ndarray, wt: np.ndarray, Ts: float, w0: np.ndarray, z0: np.ndarray,
           th0: np.ndarray, ps0: np.ndarray, extra: np.ndarray | None = None, max_nfev: int = 200,
           span: float = 0.03) -> tuple[np.ndarray, ...]:
    """Nonlinear least squares over ``(log ω, log ζ, θ, ψ)`` with the mode amplitudes and ``D``
    projected out (and ``extra`` real background columns per entry), each ``ω`` within ``± span``
    of its start. Returns ω, ζ, θ, ψ, the linear coefficients, the cost and the covariance of
    ``(log ω, log ζ)`` (the Gauss–Newton ``s² (JᵀJ)⁻¹`` of the projected functional: Golub &
    Pereyra 1973; ``s²`` the residual variance, so a misfit above the noise widens it)."""
    n = w0.size
    y = _target(H, wt)
    scale = np.sqrt(np.sum(y**2))

    def linear(x):
        phi = mode_basis(np.exp(x[:n]), np.exp(x[n:2 * n]), Ts, f)
        M = _design(phi, x[2 * n:3 * n], x[3 * n:], wt, extra)
        coef = _lsq(M, y)
        return coef, M @ coef - y

    x0 = np.concatenate([np.log(w0), np.log(z0), th0, ps0])
    lo = np.concatenate([np.log(w0 * (1 - span)), np.full(n, np.log(1e-5)), th0 - np.pi, ps0 - np.pi])
    hi = np.concatenate([np.log(w0 * (1 + span)), np.full(n, np.log(0.3)), th0 + np.pi, ps0 + np.pi])
    # a mode stays on its side of each multiple of Nyquist: its mirror image there has the same
    # sampled poles, and a continuous-time model must not trade one for the other
    nyq = np.pi / Ts
    fold = np.floor(w0 / nyq)
    lo[:n] = np.maximum(lo[:n], np.log(np.maximum(fold * nyq * (1 + 1e-4), 1e-9)))
    hi[:n] = np.minimum(hi[:n], np.log((fold + 1) * nyq * (1 - 1e-4)))
    sol = least_squares(lambda x: linear(x)[1] / scale, np.clip(x0, lo + 1e-12, hi - 1e-12),
                        bounds=(lo, hi), x_scale=np.concatenate([np.full(n, 1e-4), np.full(n, 0.05),
                                                                 np.full(2 * n, 0.05)]),
                        xtol=1e-12, ftol=1e-12, max_nfev=max_nfev)
    coef, _ = linear(sol.x)
    x = sol.x
    J = sol.jac[:, :2 * n]
    dof = max(sol.fun.size - 4 * n - coef.size, 1)
    try:
        cov = np.linalg.pinv(J.T @ J) * (2 * sol.cost / dof)
    except np.linalg.LinAlgError:
        cov = np.full((2 * n, 2 * n), np.inf)
    return (np.exp(x[:n]), np.exp(x[n:2 * n]), x[2 * n:3 * n], x[3 * n:], coef,
            float(np.sqrt(2 * sol.cost)), cov)


def alias(f_hz: float, fs_hz: float) -> tuple[float, int, int]:
    """Where a mode at ``f_hz`` shows in the band of a sampled response: ``f = k fs + s fa``
    with ``fa`` in ``[0, fs/2]``; returns ``(fa, k, s)``."""
    k = int(np.floor(f_hz / fs_hz + 0.5))
    r = f_hz - k * fs_hz
    return abs(r), k, (1 if r >= 0 else -1)


ALIASED = 2.0  # modes below this factor × the sampling rate are fitted: their aliases are in band
ROTATIONS = np.deg2rad([0.0, 45.0, 90.0, 135.0])  # a pair's orientations tried
SPLITS = (3e-4, 1e-3, 3e-3)  # relative splits a pair's local fit starts from
MAX_PAIRS = 10  # at most this many pairs (a tube's lateral modes come in x-y pairs)
TAKEN = 0.03  # no other pair is looked for within this (relative) of a pair's (a tube's are far apart)
STOP_MISFIT = 1.25  # pairs are added until the misfit is this close to the noise (1: at it)


@dataclass
class _Modes:
    """The pairs found so far (each a pair of modes, in order), and the bins near them."""

    w: np.ndarray
    z: np.ndarray
    th: np.ndarray
    ps: np.ndarray
    taken: np.ndarray  # no other pair is looked for here
    near: np.ndarray  # the bins the refinement uses

    def add(self, w, z, th, ps, taken: np.ndarray, near: np.ndarray) -> None:
        self.w, self.z = np.append(self.w, w), np.append(self.z, z)
        self.th, self.ps = np.append(self.th, th), np.append(self.ps, ps)
        self.taken |= taken
        self.near |= near


def _window(F: np.ndarray, fa: float, fc: float, zeta: float, frac: float) -> np.ndarray:
    """The bins within ``± max(frac, 4 ζ)`` × the mode's frequency of where it shows."""
    return np.abs(F - fa) <= min(max(frac, 4 * zeta), 0.1) * fc


def _start_cost(f, H, wt, Ts, w, z, th, ps, extra) -> float:
    """The projected cost of one start (the linear part solved, nothing searched)."""
    y = _target(H, wt)
    M = _design(mode_basis(w, z, Ts, f), th, ps, wt, extra)
    return float(np.sum((M @ _lsq(M, y) - y) ** 2))


def _local_pair(F, H, wt, Ts, fc, zeta, sel, keep: int = 2) -> tuple[np.ndarray, ...]:
    """A pair fitted alone on its window ``sel``, the other modes a smooth real background: the
    splits and orientations tried are ranked by their projected cost at the start, the best
    ``keep`` searched, the best result kept."""
    f = F[sel]
    fa = alias(fc, 1.0 / Ts)[0]
    extra = np.column_stack([np.ones(f.size), (f / max(fa, f[-1])) ** 2])
    z0 = np.full(2, zeta)
    starts = [(2 * np.pi * fc * (1 + d * np.array([-1.0, 1.0])), np.array([0.0, np.pi / 2]) + rot)
              for d in SPLITS for rot in ROTATIONS]
    costs = [_start_cost(f, H[sel], wt[sel], Ts, w, z0, a, a, extra) for w, a in starts]
    best = None
    for i in np.argsort(costs)[:keep]:
        w, a = starts[i]
        r = _solve(f, H[sel], wt[sel], Ts, w, z0, a, a, extra, max_nfev=30, span=0.05)
        if best is None or r[5] < best[5]:
            best = r
    return best


def _project(F, H, wt, Ts, m: _Modes) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The amplitudes and ``D`` for the modes ``m`` on every bin (weighted least squares): the
    coefficients, their design matrix and the complex residual ``H - Ĥ`` (F, 2, 2)."""
    phi = mode_basis(m.w, m.z, Ts, F)
    M = _design(phi, m.th, m.ps, wt, None)
    coef = _lsq(M, _target(H, wt))
    n = m.w.size
    out_dir = np.stack([np.cos(m.ps), np.sin(m.ps)])
    in_dir = np.stack([np.cos(m.th), np.sin(m.th)])
    R = coef[:n][None, :] * out_dir[:, None, :] * in_dir[None, :, :]  # (2, 2, n)
    Hm = np.einsum("fn,ijn->fij", phi[:, :n], R) + phi[:, n, None, None] * coef[n:n + 4].reshape(2, 2)
    return coef, M, H - Hm


def misfit(E: np.ndarray, wt: np.ndarray) -> float:
    """``sqrt(mean_ij,f |E_ij w_ij|²)``: the residual against the measured noise (1: at it)."""
    return float(np.sqrt(np.mean(np.abs(E * wt) ** 2)))


def _place(peak, fs: float, predicted: np.ndarray, F: np.ndarray) -> float | None:
    """The frequency of the mode behind ``peak``: unfolded (:func:`unfold`); a peak at the band's
    top is the rise of a mode above it, placed where the scaled design model puts the nearest one
    whose alias lies above the band, else between the band's top and Nyquist."""
    from scanctl.identify.modes import unfold

    if not peak.edge:
        return unfold(peak.f_hz, fs, predicted, ALIASED * fs)
    seen = np.array([alias(p, fs)[0] for p in predicted])
    above = predicted[seen > F[-1]]
    if above.size == 0:  # between the band's top and Nyquist: the local fit moves it
        return 0.5 * (F[-1] + 0.5 * fs)
    return float(above[np.argmin(np.abs(np.array([alias(p, fs)[0] for p in above]) - F[-1]))])


def _grow(F, H, wt, Ts, m: _Modes, design_centres: np.ndarray, scale: list[float]) -> bool:
    """Add the pair behind the strongest resonance left; ``False`` when none is left (or the
    misfit is at the noise already)."""
    from scanctl.identify.modes import next_peak

    _, _, E = _project(F, H, wt, Ts, m) if m.w.size else (None, None, H)
    if misfit(E, wt) <= STOP_MISFIT:
        return False
    peak = next_peak(F, E, wt, m.taken)
    if peak is None:
        return False
    fs = 1.0 / Ts
    if not scale:  # the first (strongest) resonance sets the design model's scale
        near = design_centres[np.argmin(np.abs(np.log(peak.f_hz / design_centres)))]
        scale.append(peak.f_hz / near)
    fc = _place(peak, fs, design_centres * scale[0], F)
    fa = alias(fc, fs)[0] if fc is not None else peak.f_hz
    log.debug("fit: a resonance at %.1f Hz (%.0f x the noise, zeta %.4f%s): a pair at %s Hz", peak.f_hz,
              peak.snr, peak.zeta, ", the band's top" if peak.edge else "", fc)
    if fc is None:  # nothing can be placed there: look elsewhere
        m.taken |= _window(F, fa, fa, peak.zeta, 0.02)
        return True
    sel = _window(F, fa, fc, peak.zeta, 0.03)
    if sel.sum() < 8:
        m.taken |= sel | (np.abs(F - fa) <= 2 * (F[1] - F[0]))
        return True
    w, z, th, ps, *_ = _local_pair(F, H, wt, Ts, fc, peak.zeta, sel)
    zm = float(z.max())
    m.add(w, z, th, ps, _window(F, fa, fc, zm, TAKEN), _window(F, fa, fc, 1.5 * zm, 0.005))
    return True


def _refine(F, H, wt, Ts, m: _Modes) -> np.ndarray:
    """All modes together (the ML refinement) on the resonant bins and ~300 log-spaced others;
    ``m`` updated in place; returns the covariance of ``(log ω, log ζ)``."""
    logsel = np.unique(np.searchsorted(F, np.geomspace(F[0], F[-1], 300)).clip(0, F.size - 1))
    use = m.near.copy()
    use[logsel] = True
    m.w, m.z, m.th, m.ps, _, _, cov = _solve(F[use], H[use], wt[use], Ts, m.w, m.z, m.th, m.ps,
                                              max_nfev=40)
    return cov


def _gain_ci(coef: np.ndarray, M: np.ndarray, y: np.ndarray, m: _Modes) -> np.ndarray:
    """(2,) 95 % half-widths of ``G_xx``, ``G_yy`` relative: the static gain is linear in the
    amplitudes and ``D`` (``G_jj = Σ_k a_k cos... / ω_k² + D_jj``), whose covariance is the
    least-squares ``s² (MᵀM)⁻¹``."""
    n = m.w.size
    s2 = float(np.sum((M @ coef - y) ** 2) / max(M.shape[0] - M.shape[1], 1))
    cov = np.linalg.pinv(M.T @ M) * s2
    out = []
    for j in range(2):
        trig = (np.cos, np.sin)[j]
        a = np.zeros(coef.size)
        a[:n] = trig(m.ps) * trig(m.th) / m.w**2
        a[n + 3 * j] = 1.0  # D_xx or D_yy
        out.append(1.96 * np.sqrt(max(a @ cov @ a, 0.0)) / max(abs(a @ coef), 1e-300))
    return np.array(out)


def _find_modes(F, H, wt, Ts, start: ModalModel) -> tuple[_Modes, np.ndarray]:
    """Pairs added at the residual's peaks until the misfit reaches the noise, refined together
    (twice at most: a refined fit may show what the first one hid)."""
    from scanctl.identify.modes import design_clusters
    from scanctl.planning.flatness import relative_participation

    centres = design_clusters(start, relative_participation(start), np.inf)
    m = _Modes(np.empty(0), np.empty(0), np.empty(0), np.empty(0), np.zeros(F.size, bool),
               np.zeros(F.size, bool))
    scale: list[float] = []
    cov = np.empty((0, 0))
    for _ in range(2):
        grown = False
        for _ in range(3 * MAX_PAIRS):
            if m.w.size >= 2 * MAX_PAIRS or not _grow(F, H, wt, Ts, m, centres, scale):
                break
            grown = True
        if m.w.size == 0:
            raise ConfigError("sensor.noise_m", "no resonance stands above the measured noise: the FRF "
                                                "is noise (raise --amplitude, or a quieter sensor)")
        if not grown and cov.size:
            break
        cov = _refine(F, H, wt, Ts, m)
    return m, cov


def fit_modal_model(frf: Frf, start: ModalModel, f_max_hz: float, meta: dict | None = None) -> ModalFit:
    """Fit a modal model (and a residual compliance) to ``frf`` below ``f_max_hz``.

    The modes come from the measurement (:mod:`scanctl.identify.modes`): a pair at the strongest
    resonance of the weighted residual (its frequency and half-power damping the start), fitted
    alone on its window from several splits and orientations, the other modes a smooth real
    background; pairs are added until the misfit against the measured noise is at it
    (``STOP_MISFIT``) or nothing stands above the noise; then all of them are refined together on
    every resonant bin and a log-spaced set of the others, with the maximum-likelihood weights.
    The amplitudes and ``D`` come last, from every bin with its weight (without a measured noise:
    the static gain anchored to the bins far below the first mode). ``start``, the design model,
    only says which branch of the sampling's fold a resonance near Nyquist belongs to, scaled by
    the measured first resonance: a tube anywhere from half to twice it is found.

    Parameters
    ----------
    frf : the measured FRF.
    start : the design model (the order of magnitude of the modes).
    f_max_hz : the highest frequency used.
    meta : stored in the identified model's ``meta``.
    """
    inband = frf.f_hz <= f_max_hz
    F, Hall = frf.f_hz[inband], frf.H[inband]
    wt_all = weights(frf, inband)
    m, cov = _find_modes(F, Hall, wt_all, frf.Ts, start)
    omega, zeta, th, ps = m.w, m.z, m.th, m.ps
    n = omega.size
    # the amplitudes and D: with measured noise, on every bin with its maximum-likelihood weight
    # (more data, less variance); without, on the bins near the modes and log-spaced away
    fin = np.ones(F.size, bool) if frf.sigma is not None else m.near | (
        np.isin(np.arange(F.size), np.searchsorted(F, np.geomspace(F[0], F[-1], 300)).clip(0, F.size - 1)))
    y = _target(Hall[fin], wt_all[fin])
    coef, M, E = _project(F[fin], Hall[fin], wt_all[fin], frf.Ts, m)
    resid = M @ coef - y
    amp = coef[:n]
    b = np.stack([np.cos(th), np.sin(th)], axis=1) * np.sqrt(np.abs(amp))[:, None]
    c = np.stack([np.cos(ps), np.sin(ps)]) * (np.sign(amp) * np.sqrt(np.abs(amp)))[None, :]
    D = coef[n:n + 4].reshape(2, 2)
    # without a noise estimate the static gain is measured, not extrapolated: far below the first
    # mode the response is G0 + G2 f² (to (f/f1)^4), fitted on the bins below f1/10
    low = F <= 0.1 * omega.min() / (2 * np.pi)
    if frf.sigma is None and low.sum() >= 3:
        X = np.column_stack([np.ones(low.sum()), F[low] ** 2])
        G0 = np.linalg.lstsq(X, Hall[low].real.reshape(low.sum(), 4), rcond=None)[0][0].reshape(2, 2)
        D = G0 - (c / omega**2) @ b
    sd = np.sqrt(np.clip(np.diag(cov), 0.0, None)) if cov.size else np.full(2 * n, np.nan)
    f_ci, z_ci = 1.96 * sd[:n], 1.96 * sd[n:]
    g_ci = _gain_ci(coef, M, y, m)
    order = np.argsort(omega)
    omega, zeta, b, c = omega[order], zeta[order], b[order], c[:, order]
    meta = dict(meta or {})
    from plant_sim.fe.fem import tag_axes  # (the FE stack, imported when a fit needs it)

    probe = ModalModel(omega, b, c, zeta, tag_axes(b), np.full((2, 2), np.nan), meta, D)
    model = ModalModel(omega, b, c, zeta, tag_axes(b), probe.static_gain(), meta, D)
    err = float(np.sqrt(np.sum(resid**2) / np.sum(y**2)))
    mis = misfit(E, wt_all[fin]) if frf.sigma is not None else float("nan")
    return ModalFit(model, err, int(F.size), mis, f_ci[order], z_ci[order], g_ci)
