"""The automatic gain design of one planned job (no cache: :mod:`.cache` keeps the designs).

It starts from a gentle integrator alone (the plant is stable; the LP keeps the integrator's
pole, so it must be there from the start): a first stage designs the PI and the shaping terms for
the rate, whatever the job (:func:`.iterate.design_base`, cached per rate: a gain schedule later
jobs at that rate start from); then the resonators join with small phase-compensated gains
(:func:`.iterate.plug_in`), and the second stage designs everything for the job
(:func:`.iterate.iterate`); resonators too slow to converge within the scan are left out
(:func:`.iterate.prune`). The result is checked on the eigenvalues of the discrete closed loop at
10 points of the family (5 frequency scalings × 2 gain ends) and its error fractions predicted
(:func:`.predict.predict_channels`). The design never sees the plant model.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from plant_sim.modal import ModalModel
from plant_sim.schema import ConfigError
from scanctl.config.controller import AutoSettings, ControllerSettings, Term
from scanctl.feedback.auto.basis import closed_loop_rho
from scanctl.feedback.auto.channels import ErrorChannels
from scanctl.feedback.auto.family import AxisModel, axis_models, scaled_model
from scanctl.feedback.auto.iterate import design_base, iterate, plug_in, prune
from scanctl.feedback.auto.method import (
    GAINS_VERSION,
    JOB_ITERS,
    MAX_ACTIVE,
    PAD_S,
    SIGMA_FLOOR_HZ,
    SIGMA_MIN_HZ,
)
from scanctl.feedback.auto.predict import predict_channels
from scanctl.feedback.auto.problem import Problem, bin_weights, build_problem, choose_harmonics, first_mode_hz
from scanctl.feedback.uncertainty import resolve_auto

log = logging.getLogger(__name__)

__all__ = ["AutoGains", "auto_gains"]


@dataclass
class AutoGains:
    """A designed controller and what it promises on the design model's family."""

    settings: ControllerSettings
    rate_hz: float
    s_max: float  # max |S| on the frequency family (fine grid)
    spectral_radius: float  # worst over the stability family (21 points are checked in the tests)
    predicted: dict[str, dict[str, float]]  # worst error fraction: family, coupling
    harmonics: list[float]
    design_s: float
    key: str
    cached: bool = False
    features: dict[str, Any] | None = None
    auto_settings: AutoSettings | None = None  # the set it was designed for (resolved), not in its JSON

    def to_json(self) -> dict[str, Any]:
        return {"settings": dataclasses.asdict(self.settings), "rate_hz": self.rate_hz, "s_max": self.s_max,
                "spectral_radius": self.spectral_radius, "predicted": self.predicted,
                "harmonics": self.harmonics, "design_s": self.design_s, "key": self.key,
                "features": self.features, "version": GAINS_VERSION}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> AutoGains:
        s = dict(d["settings"])
        for k in ("auto", "ppf", "velocity", "notch"):
            s.pop(k, None)
        terms = tuple(Term(**t) for t in s.pop("terms"))
        settings = ControllerSettings(**s, terms=terms)
        return cls(settings, d["rate_hz"], d["s_max"], d["spectral_radius"], d["predicted"],
                   d["harmonics"], d["design_s"], d["key"], True, d.get("features"))


def _job_problem(model: ModalModel, Ts: float, table: Any, auto: AutoSettings,
                 ch: ErrorChannels) -> tuple[Problem, float]:
    """The job's :class:`.problem.Problem` (resonators at the harmonics of the fast axis that
    carry the most of its error, below 3 f1 and 0.2 of the rate) and the scan's duration."""
    line_s = float(table.meta["line_s"])
    f_fast = 0.5 / line_s
    T_scan = line_s * int(table.meta["lines"])
    lobe = 1.0 / T_scan
    f1 = first_mode_hz(model)
    rate = 1.0 / Ts
    harmonics = choose_harmonics(ch.fr, ch.power(), f_fast, 2 * lobe, auto.harmonics,
                                 min(3.0 * f1, 0.2 * rate))
    f_lo = min(1.0, 0.5 / (ch.N * Ts))
    return build_problem(model, Ts, auto, harmonics, lobe, f_lo), T_scan


def _start(P: Problem, model: ModalModel, Ts: float, auto: AutoSettings, stab_check: list[AxisModel],
           base: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """``(theta, base)``: the per-rate base (designed when not given or of another size) laid into
    the job's basis (resonators at zero)."""
    nb_h = 2 + 2 * P.harm_index.size
    n_shape = P.basis.n - nb_h
    if base is None or base.size != n_shape + 2:
        base = design_base(model, Ts, auto, stab_check)
    theta = np.zeros(P.basis.n)
    theta[:2] = base[:2]
    theta[nb_h:] = base[2:]
    return theta, base


def _cost_groups(P: Problem, ch: ErrorChannels) -> np.ndarray:
    """The four error groups' weights on the LP grid, each on its largest frequencies only (99.8 %
    of its weight, at most MAX_ACTIVE for the sum and MAX_ACTIVE / 4 per group); sets ``P.w``."""
    groups = np.array([bin_weights(P.f, ch.fr, g) for g in ch.groups()])
    P.w = groups.sum(axis=0)
    active = np.zeros(P.f.size, bool)
    for w in [P.w, *groups]:
        keep = np.argsort(-w)
        cs = np.cumsum(w[keep])
        n = min(np.searchsorted(cs, 0.998 * cs[-1]) + 1, MAX_ACTIVE if w is P.w else MAX_ACTIVE // 4)
        active[keep[:n]] = True
    groups[:, ~active] = 0.0
    return groups


def _verify(P: Problem, model: ModalModel, Ts: float, auto: AutoSettings,
            theta: np.ndarray) -> tuple[float, float]:
    """``(spectral radius, max |S|)`` of the final design: the radius over 5 frequency scalings of
    the stability range × both gain ends (unstable: a ``ConfigError``), ``|S|`` on the fine grid
    over ``d = 0, ±uncertainty`` × both gain ends."""
    check = axis_models([scaled_model(model, d, g)
                         for d in np.linspace(-auto.stability_range, auto.stability_range, 5)
                         for g in (-auto.gain_uncertainty, auto.gain_uncertainty)], Ts)
    rho = closed_loop_rho(check, P.basis, theta)
    if rho >= 1.0:
        raise ConfigError("controller.gains", f"auto: the design at {1.0 / Ts:g} Hz is unstable on the "
                          f"family (spectral radius {rho:.6f})")
    K = P.Phi_fine @ theta
    perf = [scaled_model(model, d, g) for d in (-auto.uncertainty, 0.0, auto.uncertainty)
            for g in (-auto.gain_uncertainty, auto.gain_uncertainty)]
    s_max = max(float(np.max(1 / np.abs(1 + S.loop_frf(P.f_fine) * K))) for S in axis_models(perf, Ts))
    return rho, s_max


def auto_gains(model: ModalModel, Ts: float, table: Any, mode: str = "2dof",
               auto: AutoSettings | None = None, antiwindup: bool = True,
               base: np.ndarray | None = None) -> tuple[AutoGains, np.ndarray]:
    """Design the controller for one planned job (see the module docstring); no cache.

    Parameters
    ----------
    model : the design model as the loop sees it (``with_input_gain(dac.amp_gain)``).
    Ts : the job's period.
    table : its feedforward table, planned on the design model.
    mode : ``2dof`` or ``feedback``.
    auto : bounds and structure.
    antiwindup : the scanner's ``controller.antiwindup``.
    base : the per-rate base (shaping terms), when known; designed here otherwise.

    Returns
    -------
    (AutoGains, base) : the design (``key`` empty) and the per-rate base's parameters.
    """
    t0 = time.perf_counter()
    auto = resolve_auto(auto or AutoSettings(), model)
    rate = 1.0 / Ts
    ch = ErrorChannels.of(model, Ts, table, mode, auto, PAD_S)
    P, T_scan = _job_problem(model, Ts, table, auto, ch)
    stab_check = axis_models([scaled_model(model, d, auto.gain_uncertainty)
                              for d in np.linspace(-auto.stability_range, auto.stability_range, 5)], Ts)
    theta, base = _start(P, model, Ts, auto, stab_check, base)
    t_base = time.perf_counter() - t0
    rho_job = 1.0 - 2 * np.pi * SIGMA_FLOOR_HZ * Ts
    theta = plug_in(P, theta, stab_check, rho_job)
    groups = _cost_groups(P, ch)
    theta = iterate(P, theta, np.ones(P.basis.n, bool), groups, JOB_ITERS, 2 * np.pi * SIGMA_MIN_HZ, rho_job,
                    stab_check)
    theta = prune(P, theta, groups, T_scan, stab_check, rho_job)
    s = P.basis.settings(theta, antiwindup)
    rho, s_max = _verify(P, model, Ts, auto, theta)
    pred = predict_channels(ch, s, Ts)
    dt = time.perf_counter() - t0
    kept = [t.freq_hz for t in s.terms if t.zeta == 0]
    log.info("auto gains at %g Hz: %d resonators, |S| max %.2f, spectral radius %.6f, predicted error "
             "fraction x %.2f / y %.2f (family), %.2f / %.2f (coupling); designed in %.2f s (base %.2f s)",
             rate, len(kept), s_max, rho, pred["family"]["x"], pred["family"]["y"],
             pred["coupling"]["x"], pred["coupling"]["y"], dt, t_base)
    return AutoGains(s, rate, s_max, rho, pred, [float(h) for h in kept], dt, ""), base
