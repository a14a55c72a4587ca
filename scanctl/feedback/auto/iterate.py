"""The sequential LPs and the stages around them: the per-rate base, the resonators joining it,
the job's iterations, and the slow resonators left out.

Every iterate is verified before it is accepted: on the fine grid (a bound broken there becomes a
cutting plane of a re-solved LP, and the step is halved back after :data:`.method.CUT_ROUNDS`)
and on the eigenvalues of the discrete closed loop over the stability family (an iterate that
fails is halved back towards the last good one).
"""

from __future__ import annotations

import logging

import numpy as np

from plant_sim.modal import ModalModel
from scanctl.config.controller import AutoSettings
from scanctl.feedback.auto.basis import closed_loop_rho
from scanctl.feedback.auto.family import AxisModel
from scanctl.feedback.auto.lp import fine_check, group_costs, lp_step
from scanctl.feedback.auto.method import BASE_FLOOR_HZ, BASE_ITERS, CUT_ROUNDS, KI_START_G0, PRUNE_BELOW
from scanctl.feedback.auto.problem import Problem, base_weights, build_problem

log = logging.getLogger(__name__)

__all__ = ["iterate", "plug_in", "prune", "design_base"]


def _cut_and_solve(P: Problem, theta: np.ndarray, free: np.ndarray, weights: np.ndarray,
                   sigma_min: float | None, extra: np.ndarray) -> tuple[np.ndarray | None, np.ndarray]:
    """One iteration's LP, re-solved with the cutting planes a finer grid flags (the last round
    halves the step too); returns ``(a step that passes the fine grid or None, the cuts)``."""
    for rnd in range(CUT_ROUNDS + 1):
        step = lp_step(P, theta, free, weights, sigma_min, extra)
        if step is None:
            return None, extra
        for _ in range(3 if rnd == CUT_ROUNDS else 1):  # the last round: halve the step too
            smax_f, bad = fine_check(P, step, theta)
            if bad.size == 0:
                return step, extra
            log.debug("design: cutting planes at %d frequencies (|S| max %.3f): %s", bad.size, smax_f,
                      np.array2string(bad[:8], precision=1))
            extra = np.unique(np.concatenate([extra, bad]))
            step = 0.5 * (step + theta)
    return None, extra


def _stable_step(P: Problem, cand: np.ndarray, theta: np.ndarray, check_models: list[AxisModel],
                 rho_max: float) -> tuple[np.ndarray | None, float]:
    """``cand``, halved back towards ``theta`` up to 4 times until every closed loop of
    ``check_models`` has a spectral radius below ``rho_max`` (the eigenvalues have the last word)."""
    for _ in range(4):
        rho = closed_loop_rho(check_models, P.basis, cand)
        if rho < rho_max:
            return cand, rho
        cand = 0.5 * (cand + theta)
    return None, rho


def iterate(P: Problem, theta: np.ndarray, free: np.ndarray, groups: np.ndarray, iters: int,
            sigma_min: float | None, rho_max: float, check_models: list[AxisModel]) -> np.ndarray:
    """Sequential LPs from a verified ``theta``; returns the best iterate whose closed loops all
    have a spectral radius below ``rho_max`` on ``check_models``.

    ``groups`` (G, F): the weights of G error groups on the grid. The cost is the worst group's
    mean squared error fraction; each LP minimises the groups' sum weighted by their last value
    (multiplicative weights towards the minimax)."""
    groups = np.atleast_2d(groups)
    J = group_costs(P, theta, groups)
    best, best_cost = theta, float(J.max())
    weights = (J / J.sum()) @ groups
    extra = np.zeros(0)
    for it in range(iters):
        cand, extra = _cut_and_solve(P, theta, free, weights, sigma_min, extra)
        if cand is None:
            log.debug("design: iteration %d found no better controller", it)
            break
        cand, rho = _stable_step(P, cand, theta, check_models, rho_max)
        if cand is None:
            log.debug("design: iteration %d unstable on the family (%.7f >= %.7f), stopping", it, rho,
                      rho_max)
            break
        theta = cand
        J = group_costs(P, theta, groups)
        c = float(J.max())
        weights = (J / J.sum()) @ groups
        log.debug("design: iteration %d cost %.4g (groups %s, spectral radius %.6f)", it, c,
                  np.array2string(J, precision=3), rho)
        if c < best_cost:
            best, best_cost = theta, c
    return best


def _joined(P: Problem, theta: np.ndarray, sigma: float) -> np.ndarray:
    """``theta`` with the integrator (unless the base's converges at ``sigma`` already) and every
    resonator set to make its own closed-loop pole decay at ``sigma`` on the design model."""
    B = P.basis
    G0 = P.G0_loop
    th = theta.copy()
    cols = [0] + list(range(2 + 2 * P.harm_index.size, B.n))  # kp and shaping: K(0) without ki
    K0 = B.response(np.array([1e-3]))[0, cols] @ theta[cols]
    T0 = G0 / (1 + G0 * K0.real)
    if T0 > 0 and theta[1] * B.scale[1] * T0 < sigma:  # the base's integrator, or one converging at sigma
        th[1] = sigma / T0 / B.scale[1]
    T = P.harm_T(th)
    for k, j in enumerate(P.harm_index):
        c = sigma * np.exp(-1j * np.angle(T[k])) / abs(T[k])
        th[j], th[j + 1] = c.real / B.scale[j], c.imag / B.scale[j + 1]
    return th


def plug_in(P: Problem, theta: np.ndarray, check_models: list[AxisModel], rho_max: float) -> np.ndarray:
    """The integrator and the resonators joined to a base, each with the gain that makes its own
    closed-loop pole decay at ``sigma`` on the design model: ``c = sigma exp(-j arg T) / |T|``,
    ``T`` the loop it sees (``ki = sigma / T(0)`` for the integrator; the phase-compensation rule
    of Yepes et al., IEEE Trans. Power Electron. 25:1692, 2010). ``sigma`` is tried from twice the
    least allowed up (too slow) and down (too strong) until every closed loop of ``check_models``
    stays below ``rho_max``; what cannot join stays out."""
    floor = (1.0 - rho_max) / P.basis.Ts  # rad/s
    for fac in (3.0, 6.0, 1.5, 12.0, 1.2, 24.0):
        sigma = fac * floor
        th = _joined(P, theta, sigma)
        rho = closed_loop_rho(check_models, P.basis, th)
        log.debug("design: start with sigma %.3g rad/s: spectral radius %.7f", sigma, rho)
        if rho < rho_max:
            return th
    log.debug("design: the integrator and resonators could not join the base")
    return theta


def prune(P: Problem, theta: np.ndarray, groups: np.ndarray, T_scan: float, check_models: list[AxisModel],
          rho_max: float) -> np.ndarray:
    """Resonators too slow to converge within the scan (decay rate x scan < PRUNE_BELOW) left
    out, when the bounds still hold and the cost grows by less than 2 %: each costs the loop two
    states every tick and does next to nothing in that time."""
    T = P.harm_T(theta)
    B = P.basis
    out = theta.copy()
    for k, j in enumerate(P.harm_index):
        c = (theta[j] * B.scale[j]) + 1j * (theta[j + 1] * B.scale[j + 1])
        if (c * T[k]).real * T_scan < PRUNE_BELOW:
            out[j: j + 2] = 0.0
    if np.array_equal(out, theta):
        return theta
    smax, bad = fine_check(P, out, out)
    if (bad.size or closed_loop_rho(check_models, B, out) >= rho_max
            or group_costs(P, out, groups).max() > 1.02 * group_costs(P, theta, groups).max()):
        return theta
    log.debug("design: %d slow resonators left out", int(np.sum(out[P.harm_index] != theta[P.harm_index])))
    return out


def design_base(model: ModalModel, Ts: float, auto: AutoSettings, stab_check: list[AxisModel]) -> np.ndarray:
    """The rate's base, ``[kp, ki, shaping terms...]``, whatever the job (no resonators): PI +
    shaping from a gentle integrator alone (the paper's PI is stable up to ki G0 ~ 57 rad/s; the
    LP keeps the integrator's pole, so it must be there from the start)."""
    P = build_problem(model, Ts, auto, np.zeros(0), 1.0, 1.0)
    free = np.ones(P.basis.n, bool)
    th0 = np.zeros(P.basis.n)
    th0[1] = KI_START_G0 / (2 * np.pi * P.basis.f1)
    # every pole of the base's loops decays at BASE_FLOOR_HZ at least, so that the resonators
    # have room to join
    rho_base = 1.0 - 2 * np.pi * BASE_FLOOR_HZ * Ts
    return iterate(P, th0, free, base_weights(P), BASE_ITERS, None, rho_base, stab_check)
