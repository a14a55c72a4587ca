"""PI + velocity + notch gains for a job by differential evolution: an opt-in alternative.

Opt-in only: ``scanctl tune --job JOB --method search`` (minutes). Every run with ``gains: auto``,
and ``scanctl tune --job JOB`` by default, use the design of :mod:`scanctl.feedback.auto` (seconds,
cached); this search is kept for fixed-gain configs and as the benchmark's reference
(``bench/tune.py``).

:mod:`scanctl.feedback.tuning` shapes ``|S|`` over generic bands. This module designs for the job the
loop will play: the feedforward table planned on the design model is run, in simulation, through
the closed loop around a *family* of plants derived from the design model alone,

``P_(d,g)``: every mode frequency ``× (1 + d)`` and every modal input gain ``× (1 + d)^2 (1 + g)``,

i.e. the tube with a sample a few per cent heavier or lighter than designed (which leaves the
static gain ``Σ c_k b_k / ω_k²`` alone, as a mass change leaves the stiffness alone) and a static
gain off by ``g`` (the piezo coefficient, the sensor calibration). The paper's test model is such
an error (−1.6 % on the first mode, +0.13 % static gain, §4) plus eccentricity; it is never used
here.

The design minimises ``max max_axis rms_2dof / rms_ff + 0.1 · mean`` over the four corners
``d = ±uncertainty``, ``g = ±gain_uncertainty`` (rms over the job's active samples against the
desired raster: how much of the feedforward's error the loop leaves), subject to

- a stable discrete closed loop at ``d = 0, ±stability_range / 2, ±stability_range``,
- ``|S| <= ms_max`` on ``d = 0, ±uncertainty`` (modulus margin ``1 / ms_max``),

by differential evolution (Storn & Price, J. Global Optim. 11:341, 1997) over the dimensionless
parameters of :func:`scanctl.feedback.tuning.settings_from`, starting, when asked to, from the scanner's
present gains.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.optimize import differential_evolution

from plant_sim.chain import ModalPlant
from plant_sim.modal import ModalModel
from plant_sim.schema import ConfigError
from scanctl.config.controller import ControllerSettings
from scanctl.feedback.design import scaled_model
from scanctl.feedback.stability import closed_loop, closed_loop_matrix
from scanctl.feedback.tuning import axis_response, controller_response, params_from, settings_from
from scanctl.metrics import active_rms

__all__ = ["BOUNDS", "NOTCH_BOUNDS", "STABLE_BELOW", "INFEASIBLE", "scaled_model", "LinearPlant",
           "closed_loop_run", "JobObjective", "SearchedGains", "search_gains", "JobDesign", "design_for_job"]

# search box of settings_from's parameters, per damping law; the notch adds its three
BOUNDS = {
    "velocity": [(0.0, 0.06), (0.0, 4000.0), (0.0, 1.5), (0.8, 6.0), (0.01, 1.0)],
    "ppf": [(0.0, 0.06), (0.0, 4000.0), (0.0, 0.9), (0.7, 1.6), (0.05, 1.0)],
    "none": [(0.0, 0.06), (0.0, 4000.0), (0.0, 1e-12), (1.0, 1.0 + 1e-12), (1.0, 1.0 + 1e-12)],
}
NOTCH_BOUNDS = [(5.0, 30.0), (0.0, 0.2), (0.05, 1.5)]  # centre / f1, zeta_zero, width
STABLE_BELOW = 0.9995  # spectral radius a design may have: slowest pole decays in < 2000 ticks
INFEASIBLE = 5.0  # cost floor of a design outside the constraints (a feasible one scores < 2)


@dataclass(frozen=True)
class LinearPlant:
    """``s+ = A s + B u``, ``w = C s``: :class:`plant_sim.chain.ModalPlant`'s matrices (picklable)."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray

    @classmethod
    def of(cls, model: ModalModel, Ts: float) -> LinearPlant:
        p = ModalPlant(model, Ts)
        return cls(p.A, p.B, p.C)


def closed_loop_run(plant: LinearPlant, s: ControllerSettings, Ts: float, u_ff: np.ndarray,
                    w_ref: np.ndarray) -> np.ndarray:
    """``w`` of the linear 2dof loop (no noise, no limits) on ``plant``: the same arithmetic as
    :class:`scanctl.runtime.loop.ControlLoop` with :class:`drivers.sim.SimDriver`, as one state update
    (``ControllerSettings(damping="none")``: the feedforward alone)."""
    A, B, C = closed_loop(plant.A, plant.B, plant.C, s, Ts)
    x = np.zeros(A.shape[0])
    Bu = np.hstack([u_ff, w_ref]) @ B.T
    out = np.empty((len(u_ff), 2))
    for n in range(len(u_ff)):
        out[n] = C @ x
        x = A @ x + Bu[n]
    return out


@dataclass
class JobObjective:
    """The design cost, picklable so differential evolution can spread it over processes."""

    design: ModalModel
    Ts: float
    damping: str
    u_ff: np.ndarray
    w_ref: np.ndarray
    w_des: np.ndarray
    active: np.ndarray
    uncertainty: float
    stability_range: float
    ms_max: float
    gain_uncertainty: float = 0.005

    def __post_init__(self) -> None:
        m = self.design
        self.G0 = float(m.static_gain()[0, 0])
        self.f1 = float(m.f_hz[m.modes_of("x")[0]])
        u, g = self.uncertainty, self.gain_uncertainty
        self.perf = [LinearPlant.of(scaled_model(m, d, gg), self.Ts) for d in (-u, u) for gg in (-g, g)]
        off = ControllerSettings(damping="none")
        self.ff_rms = [active_rms(closed_loop_run(p, off, self.Ts, self.u_ff, self.w_ref), self.w_des,
                                  self.active) for p in self.perf]
        r = self.stability_range
        self.stab = [scaled_model(m, d) for d in (-r, -r / 2, 0.0, r / 2, r)]
        self.f = np.geomspace(2.0, 0.4999 / self.Ts, 6000)
        self.z = np.exp(2j * np.pi * self.f * self.Ts)
        self.G = [axis_response(scaled_model(m, d), self.Ts, self.f) for d in (-u, 0.0, u)]

    def settings(self, p: np.ndarray) -> ControllerSettings:
        return settings_from(p, self.damping, self.G0, self.f1, 0.5 / self.Ts)

    def s_max(self, s: ControllerSettings) -> float:
        K = controller_response(s, self.Ts, self.f)
        return max(float(np.abs(1.0 / (1.0 + G * K / self.z)).max()) for G in self.G)

    def stable(self, s: ControllerSettings) -> bool:
        return all(np.abs(np.linalg.eigvals(closed_loop_matrix(m, s, self.Ts))).max() < STABLE_BELOW
                   for m in self.stab)

    def ratios(self, s: ControllerSettings) -> np.ndarray:
        """(family member, axis): active rms of 2dof over that of the feedforward alone."""
        return np.array([active_rms(closed_loop_run(p, s, self.Ts, self.u_ff, self.w_ref),
                                    self.w_des, self.active) / ff
                         for p, ff in zip(self.perf, self.ff_rms, strict=True)])

    def __call__(self, p: np.ndarray) -> float:
        s = self.settings(p)
        excess = self.s_max(s) - self.ms_max
        if excess > 0:
            return INFEASIBLE + excess
        if not self.stable(s):
            return 2 * INFEASIBLE
        q = self.ratios(s)
        return float(q.max() + 0.1 * q.mean())


@dataclass
class SearchedGains:
    """The search's best gains and what it measured of them."""

    settings: ControllerSettings
    cost: float
    ratios: np.ndarray  # (4 family members, 2 axes)
    s_max: float
    generations: int
    evaluations: int
    seeded: bool  # the start gains were in the first generation


def search_gains(design: ModalModel, Ts: float, u_ff: np.ndarray, w_ref: np.ndarray,
                 w_des: np.ndarray, active: np.ndarray, damping: str = "velocity",
                 notch: bool = True, uncertainty: float = 0.02, stability_range: float = 0.05,
                 gain_uncertainty: float = 0.005,
                 ms_max: float = 2.5, maxiter: int = 60, popsize: int = 12, seed: int = 2,
                 workers: int = 1, progress: Callable[[int, float], None] | None = None,
                 start: ControllerSettings | None = None) -> SearchedGains:
    """Robust gains for one planned job (tables from the planner on ``design``); see the module
    docstring for the family, the cost and the constraints. ``start`` (e.g. the scanner's
    present gains) joins the first generation when it lies inside the search box."""
    obj = JobObjective(design, Ts, damping, u_ff, w_ref, w_des, active, uncertainty,
                       stability_range, ms_max, gain_uncertainty)
    bounds = BOUNDS[damping] + (NOTCH_BOUNDS if notch and damping != "none" else [])
    x0 = None
    if start is not None and start.damping == damping:
        x0 = params_from(start, obj.G0, obj.f1)[: len(bounds)]
        if not all(lo <= v <= hi for v, (lo, hi) in zip(x0, bounds, strict=True)):
            x0 = None
    gen = [0]

    def callback(intermediate_result) -> None:
        gen[0] += 1
        if progress is not None:
            progress(gen[0], float(intermediate_result.fun))

    r = differential_evolution(obj, bounds, maxiter=maxiter, popsize=popsize, seed=seed,
                               workers=workers, updating="deferred",  # same result for any workers
                               tol=1e-4, polish=False, callback=callback, x0=x0)
    s = obj.settings(r.x)
    if r.fun >= INFEASIBLE:
        raise ConfigError("rate", f"no design at {1 / Ts:g} Hz met |S| <= {ms_max:g} and stability "
                          f"over ±{100 * stability_range:g} %; raise --ms-max or the budget")
    return SearchedGains(s, float(r.fun), obj.ratios(s), obj.s_max(s), gen[0], int(r.nfev), x0 is not None)


# the names of before (scripts and tests use them)
JobDesign = SearchedGains
design_for_job = search_gains
