"""One step of the design: a linear programme over the controller's parameters (HiGHS).

``K = Phi theta`` is linear in ``theta`` (:class:`.basis.Basis`). For the last controller ``Kc``,
which stabilises plant ``G_i``,

``l_i(K) = Re[(1 + G_i K) conj(1 + G_i Kc)] / |1 + G_i Kc| <= |1 + G_i K|``

is linear in ``theta``, and ``l_i > 0`` on the whole unit circle keeps ``K`` stabilising ``G_i``
(the Nyquist winding of ``1 + G_i K`` cannot change) while ``l_i >= 1/ms_max`` bounds ``|S_i|``
(Karimi & Galdos, Automatica 46:1388, 2010; Karimi, Nicoletti & Zhu, Int. J. Robust Nonlinear
Control 28:3766, 2018). The rows, in order:

- ``l_i >= 1/ms_max`` on the frequency family, ``l_i >= STAB_BOUND`` on the stability family;
- ``l_i >= (1 - tau) |G_i| / (PS_MAX G0)``, softly (``tau`` paid for in the cost);
- ``u_f <= l_i(f)`` and ``s_f >= 1/u_f^2`` by tangents: the cost ``sum_f W(f) s_f`` is a
  tangent-plane bound on ``sum_f W(f) max_i |S_i(f)|^2`` (by Parseval the mean squared fraction
  of the error the loop leaves);
- ``|K| G0 <= k_max`` above 1.5 f1 (inside an octagon);
- every resonator converging: ``Re(c_h T_h) >= sigma_min`` (Yepes et al., IEEE Trans. Power
  Electron. 25:1692, 2010), and the integrator's corner ``ki / kp >= 2 pi KI_CORNER f1``.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from scanctl.feedback.auto.method import (
    KI_CORNER,
    KI_MIN_G0,
    LP_MAX_ITER,
    PS_MAX,
    ROW_FACTOR,
    STAB_BOUND,
    W_TAU,
)
from scanctl.feedback.auto.problem import Problem

log = logging.getLogger(__name__)

__all__ = ["lp_step", "group_costs", "fine_check"]

_DUMP: list | None = None  # set to a list to collect the LPs (bench, debugging)


@dataclass
class _Rows:
    """The LP's inequality rows ``A x <= b`` over ``x = [theta_free, u (na), s (na), tau]``."""

    nv: int
    na: int
    rows: list[np.ndarray] = field(default_factory=list)
    rhs: list[np.ndarray] = field(default_factory=list)

    @property
    def nvar(self) -> int:
        return self.nv + 2 * self.na + 1

    def pad(self, M: np.ndarray) -> np.ndarray:
        """Rows over ``theta_free`` alone, widened to every variable."""
        return np.hstack([M, np.zeros((M.shape[0], 2 * self.na + 1))])

    def add(self, M: np.ndarray, b: np.ndarray) -> None:
        self.rows.append(M)
        self.rhs.append(b)


def _with_cuts(P: Problem, weights: np.ndarray, extra_f: np.ndarray | None):
    """The LP grid with the cutting planes' frequencies appended (weight 0, always rows)."""
    f, Phi, G_perf, G_stab = P.f, P.Phi, P.G_perf, P.G_stab
    if extra_f is not None and extra_f.size:
        f = np.concatenate([f, extra_f])
        Phi = np.vstack([Phi, P.basis.response(extra_f)])
        G_perf = [np.concatenate([g, gf]) for g, gf in zip(G_perf, P.plants_perf(extra_f), strict=True)]
        G_stab = [np.concatenate([g, gf]) for g, gf in zip(G_stab, P.plants_stab(extra_f), strict=True)]
        weights = np.concatenate([weights, np.zeros(extra_f.size)])
    forced = np.zeros(f.size, bool)
    forced[P.f.size:] = True
    return Phi, G_perf, G_stab, weights, forced


def _sensitivity_rows(R: _Rows, P: Problem, G_perf: list, G_stab: list, Pf: np.ndarray, Kc: np.ndarray,
                      Kfix: np.ndarray, forced: np.ndarray, sel: np.ndarray) -> tuple[float, list]:
    """The ``|1 + L|`` rows of every plant; returns ``(tau's upper bound, the linearised l_i of the
    frequency family at the cost's frequencies)``."""
    tau_c = 0.0
    lin_perf = []
    for i, G in enumerate(G_perf + G_stab):
        q = 1 + G * Kc
        aq = np.abs(q)
        Mx = (G[:, None] * Pf * np.conj(q)[:, None]).real / aq[:, None]
        c0 = ((1 + G * Kfix) * np.conj(q)).real / aq
        perf = i < len(G_perf)
        # hard: |S| <= ms_max (3 % inside, so that it holds between grid points and at the static
        # gain's lower end too) or, on the stability family, |1 + L| >= STAB_BOUND; never above
        # |1 + L| now (theta stays feasible)
        hard = np.minimum(1 / (0.97 * P.ms_max) if perf else STAB_BOUND, 0.999 * aq)
        # far from its bound a row rarely binds in one step: the fine grid's cutting planes (always
        # rows) catch those that would
        near = (aq < ROW_FACTOR * hard) | forced
        R.add(R.pad(-Mx[near]), (c0 - hard)[near])
        # soft: the damping bound |1 + L| >= |G| / (ps_max G0), as l_i >= (1 - tau) bound with
        # tau >= 0 paid for in the cost and no larger than theta needs: the LP closes in on it
        ps = np.abs(G) / (PS_MAX * P.G0_loop)
        on = (ps > hard) & ((aq < ROW_FACTOR * ps) | forced)
        if on.any():
            tau_c = max(tau_c, float(np.max(1 - aq[on] / ps[on])))
            M = R.pad(-Mx[on])
            M[:, -1] = -ps[on]
            R.add(M, c0[on] - ps[on])
        if i < len(G_perf):
            lin_perf.append((Mx[sel], c0[sel]))
    return tau_c, lin_perf


def _cost_rows(R: _Rows, lin_perf: list, lc: np.ndarray) -> None:
    """``u_f <= l_i(f)`` (u: the worst model's lower bound of ``|1 + L|``) and ``s_f >= 1/u_f^2``
    by its tangents at ``0.7, 1, 1.8`` times the present ``lc``."""
    na, nv = R.na, R.nv
    eye = np.eye(na)
    for Mx, c0 in lin_perf:
        R.add(np.hstack([-Mx, eye, np.zeros((na, na + 1))]), c0)
    for cut in (0.7, 1.0, 1.8):
        a = cut * lc
        R.add(np.hstack([np.zeros((na, nv)), -np.diag(2 / a**3), -eye, np.zeros((na, 1))]), -3 / a**2)


def _gain_rows(R: _Rows, P: Problem, Pf: np.ndarray, Kc: np.ndarray, Kfix: np.ndarray) -> None:
    """``|K| G0 <= k_max`` above 1.5 f1: inside the octagon (or no worse than now)."""
    B = P.basis
    hi = np.flatnonzero(P.f >= 1.5 * B.f1)[::6]
    ndir = 6
    for m in range(ndir):
        a = np.exp(-2j * np.pi * m / ndir)
        R.add(R.pad((Pf[hi] * a).real * B.G0),
              np.maximum(P.k_max * np.cos(np.pi / ndir), (Kc[hi] * a).real * B.G0 * 1.0001)
              - (Kfix[hi] * a).real * B.G0)


def _resonator_rows(R: _Rows, P: Problem, theta: np.ndarray, free: np.ndarray, fr: np.ndarray,
                    sigma_min: float) -> None:
    """Each free resonator's decay rate ``Re(c_h T_h)`` at least ``sigma_min``, or no slower than
    now (theta stays feasible: the estimate from the last loop may be off; the eigenvalues decide)."""
    B = P.basis
    T = P.harm_T(theta)
    for k, j in enumerate(P.harm_index):
        if not (free[j] and free[j + 1]):
            continue
        row = np.zeros(R.nvar)
        jj = int(np.searchsorted(fr, j))
        row[jj], row[jj + 1] = -T[k].real * B.scale[j], T[k].imag * B.scale[j + 1]
        cur = theta[j] * B.scale[j] * T[k].real - theta[j + 1] * B.scale[j + 1] * T[k].imag
        target = max(sigma_min, min(2 * sigma_min, 0.7 * cur))
        R.add(row[None, :], np.array([-min(target, cur - 1e-3 * abs(cur))]))


def _corner_row(R: _Rows, P: Problem, theta: np.ndarray, fr: np.ndarray) -> None:
    """The integrator's corner ``ki / kp`` at least ``KI_CORNER f1``, so that it acts within a line
    (a ramp, the staircase that the x-y coupling carries into y, leaves a constant error, not a
    growing one): ``a kp - ki <= 0``, or no worse than now."""
    B = P.basis
    a = 2 * np.pi * KI_CORNER * B.f1
    row = np.zeros(R.nvar)
    j0, j1 = int(np.searchsorted(fr, 0)), int(np.searchsorted(fr, 1))
    row[j0], row[j1] = a * B.scale[0], -B.scale[1]
    cur = a * B.scale[0] * theta[0] - B.scale[1] * theta[1]
    R.add(row[None, :], np.array([max(0.0, cur)]))


def _solve(R: _Rows, P: Problem, theta: np.ndarray, free: np.ndarray, fr: np.ndarray, wn: np.ndarray,
           lc: np.ndarray, tau_c: float) -> np.ndarray | None:
    """The LP's cost and bounds, solved by HiGHS (dual simplex); ``theta`` with its free entries
    replaced, or ``None``."""
    from scipy import sparse
    from scipy.optimize import linprog

    nv, na = R.nv, R.na
    A_ub = sparse.csr_matrix(np.vstack(R.rows))
    b_ub = np.concatenate(R.rhs)
    cost = np.concatenate([np.zeros(nv + na), wn, [W_TAU]])
    bounds = [(None, None)] * nv + [(0.5 * v, 3.0 * v) for v in lc] + [(0, None)] * na + [(0.0, tau_c + 1e-9)]
    if free[1]:  # an integrator (creep, drift, a gain error): at least KI_MIN_G0 once it is there
        ki_lo = min(KI_MIN_G0 / (2 * np.pi * P.basis.f1), theta[1]) if theta[1] > 0 else 0.0
        bounds[int(np.searchsorted(fr, 1))] = (ki_lo, None)
    if _DUMP is not None:
        _DUMP.append((cost, A_ub, b_ub, bounds))
    t0 = time.perf_counter()
    r = linprog(cost, A_ub=A_ub, b_ub=b_ub, bounds=bounds, method="highs-ds",
                options={"maxiter": LP_MAX_ITER, "presolve": False})
    log.debug("design LP: %d x %d, %d iterations, %.0f ms", A_ub.shape[0], A_ub.shape[1], r.nit,
              1e3 * (time.perf_counter() - t0))
    if r.status != 0 or r.x is None:
        log.debug("design LP: %s", r.message)
        return None
    out = theta.copy()
    out[fr] = r.x[:nv]
    return out


def lp_step(P: Problem, theta: np.ndarray, free: np.ndarray, weights: np.ndarray,
            sigma_min: float | None, extra_f: np.ndarray | None = None) -> np.ndarray | None:
    """One linear programme around ``theta`` (see the module docstring); ``None`` when HiGHS gives
    no answer.

    Parameters
    ----------
    P : the problem.
    theta : the last (verified) parameters, the linearisation point.
    free : which parameters the LP may change.
    weights : the cost's weight per LP grid frequency.
    sigma_min : the resonators' least decay rate (rad/s); ``None``: no resonator rows.
    extra_f : cutting planes: frequencies where a finer grid found a bound broken.
    """
    Phi, G_perf, G_stab, weights, forced = _with_cuts(P, weights, extra_f)
    fr = np.flatnonzero(free)
    sel = np.flatnonzero(weights > 0)
    R = _Rows(fr.size, sel.size)
    wn = weights[sel] / weights[sel].sum()
    Kc = Phi @ theta
    Kfix = Phi[:, ~free] @ theta[~free]
    Pf = Phi[:, fr]
    tau_c, lin_perf = _sensitivity_rows(R, P, G_perf, G_stab, Pf, Kc, Kfix, forced, sel)
    lc = np.min([np.abs(1 + G[sel] * Kc[sel]) for G in G_perf], axis=0)
    _cost_rows(R, lin_perf, lc)
    _gain_rows(R, P, Pf, Kc, Kfix)
    if sigma_min is not None:
        _resonator_rows(R, P, theta, free, fr, sigma_min)
    if free[0] and free[1] and theta[1] > 0 and KI_CORNER > 0:
        _corner_row(R, P, theta, fr)
    return _solve(R, P, theta, free, fr, wn, lc, tau_c)


def group_costs(P: Problem, theta: np.ndarray, groups: np.ndarray) -> np.ndarray:
    """Each group's ``sum_f W(f) max_i |S_i(f)|^2`` (its mean squared error fraction)."""
    K = P.Phi @ theta
    s2 = np.max([1 / np.abs(1 + G * K) ** 2 for G in P.G_perf], axis=0)
    return groups @ s2 + 1e-12


def fine_check(P: Problem, theta: np.ndarray, theta_c: np.ndarray) -> tuple[float, np.ndarray]:
    """``(max |S| on the frequency family, frequencies where a bound fails)`` on the fine grid."""
    K = P.Phi_fine @ theta
    Kc = P.Phi_fine @ theta_c
    bad = []
    smax = 0.0
    for i, G in enumerate(P.G_perf_fine + P.G_stab_fine):
        perf = i < len(P.G_perf_fine)
        q = 1 + G * K
        qc = 1 + G * Kc
        if perf:
            smax = max(smax, float(np.max(1 / np.abs(q))))
        lim = np.minimum(1 / P.ms_max if perf else 0.98 * STAB_BOUND, 0.999 * np.abs(qc))
        bad.append(P.f_fine[((q * np.conj(qc)).real <= 0) | (np.abs(q) < lim)])
    bad = np.unique(np.concatenate(bad)) if bad else np.zeros(0)
    if bad.size > 24:  # the worst few of each cluster are enough as cutting planes
        bad = bad[np.linspace(0, bad.size - 1, 24).astype(int)]
    return smax, bad
