"""Hysteresis and creep of the tube, identified through the driver from a step and a slow triangle.

Per axis (the other at 0 V) the loop plays, feedback off, through the real path (DAC, amplifier,
tube, sensor): a ramp from 0 to ``+U`` (``ramp_s``), a hold of ``hold_s`` (the creep), then a
full-range triangle ``+U → −U → +U`` at ``triangle_hz`` for ``periods`` periods (quasi-static: the
first mode is hundreds of times faster), ``U = amplitude_frac`` × the range. The ramp is a raised
cosine, so it hardly rings the modes. The plant starts
virgin (as every run does), so the play states of the commanded voltage are known exactly.

The tube is modelled as the design model's linear dynamics behind the nonlinearity of
:mod:`plant_sim.hysteresis`, ``w = G[Creep[H[g u]]]``. Both are linear in their parameters given
the other, so the fit alternates (two passes):

1. **creep** on the hold: ``w ≈ G[B_0 v + Σ_j B_j c_j(v)]`` with ``c_j`` the relaxations of the
   hysteresis output ``v`` (first pass: of ``g u``) for a fixed grid of time constants (half a
   decade apart, from ``hold_s / 100`` to ``hold_s``: longer ones cannot be told from a drift in
   the hold), ``B ≥ 0`` by non-negative least squares; ``f_j = B_j / B_0``;
2. **hysteresis** on the triangle: ``w ≈ Σ_i p_i G[Creep[z_i]]``, ``z_i`` the play states of ``g u``
   with thresholds ``r_i = i/n · g U``, ``p ≥ 0`` by non-negative least squares
   (``scipy.optimize.nnls``; the identification the PI model is made for, Kuhnen 2003).

``G[·]`` is the design model's exact sampled response (as :func:`plant_sim.zoh.simulate`), so the
fitted weights also absorb the design model's static-gain error: through the inverse the table
gets the gain the design model assumed.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from plant_sim.hysteresis import Creep, Hysteresis, creep_output, creep_states, major_loop_width, play_states
from plant_sim.modal import ModalModel
from plant_sim.schema import ConfigError
from plant_sim.zoh import discretize
from scanctl.config.scanner import ScannerConfig
from scanctl.runtime.hooks import RunStopped
from scanctl.runtime.run import play_table

log = logging.getLogger(__name__)

__all__ = ["TriangleExperiment", "HysteresisFit", "triangle_experiment", "creep_taus", "fit_axis",
           "identify_hysteresis"]


@dataclass(frozen=True)
class TriangleExperiment:
    """The per-axis table (commanded volts) and where its parts start (samples)."""

    u: np.ndarray  # (N,) commanded volts of the driven axis
    Ts: float
    amplitude_v: float  # U, commanded volts
    hold_start: int
    triangle_start: int


@dataclass(frozen=True)
class HysteresisFit:
    """What was identified: the operators, how well they fit, the costs.

    Attributes
    ----------
    model : the design model with the identified ``hysteresis`` and ``creep``.
    fit_error : per axis, RMS misfit on the triangle over its peak-to-peak output.
    width : per axis, the identified major loop's opening at ±``amplitude_v`` × gain (fraction).
    plant_time_s, wall_s : plant time played (both axes) and wall time.
    """

    model: ModalModel
    fit_error: tuple[float, float]
    width: tuple[float, float]
    amplitude_v: float
    plant_time_s: float
    wall_s: float


def triangle_experiment(scanner: ScannerConfig, rate_hz: float, triangle_hz: float = 1.0, periods: int = 2,
                        hold_s: float = 10.0, ramp_s: float = 0.05, amplitude_frac: float = 0.95
                        ) -> TriangleExperiment:
    """Ramp, hold and triangle for one axis (module docstring), within the scanner's range.

    Parameters
    ----------
    scanner : its commanded range sets ``U``.
    rate_hz : the sampling rate.
    triangle_hz : the triangle's frequency.
    periods : full triangle periods.
    hold_s : the hold after the ramp (s).
    ramp_s : the ramp from 0 to ``U`` (s).
    amplitude_frac : ``U`` over the commanded range (below 1: no clamp at the corners).
    """
    Ts = 1.0 / rate_hz
    U = amplitude_frac * scanner.command_limit_v
    n_ramp = max(1, round(ramp_s * rate_hz))
    n_hold = round(hold_s * rate_hz)
    n_tri = round(periods * rate_hz / triangle_hz)
    ramp = U * 0.5 * (1.0 - np.cos(np.pi * np.arange(1, n_ramp + 1) / n_ramp))  # rings the modes little
    phase = np.arange(1, n_tri + 1) * Ts * triangle_hz  # periods, from the top corner
    tri = U * (1.0 - 4.0 * np.abs(phase - np.floor(phase + 0.5)))
    u = np.concatenate([[0.0], ramp, np.full(n_hold, U), tri])
    return TriangleExperiment(u, Ts, U, 1 + n_ramp, 1 + n_ramp + n_hold)


def creep_taus(hold_s: float) -> np.ndarray:
    """The grid of creep time constants the hold can tell apart: half a decade apart, from
    ``hold_s / 100`` (shorter ones blur into the ramp and the instantaneous gain) to ``hold_s``."""
    return hold_s * 10.0 ** (-0.5 * np.arange(4, -1, -1))


def _response(design: ModalModel, v: np.ndarray, axis: int, Ts: float) -> np.ndarray:
    """(N, k) the design's sampled output ``axis`` for each column of ``v`` (N, k) on input ``axis``:
    :func:`plant_sim.zoh.simulate`'s arithmetic, all columns in one filter per mode."""
    from scipy.signal import lfilter

    d = discretize(design, Ts)
    out = np.zeros_like(v)
    for k in range(d.n_modes):
        A, B = d.Ad[k], d.Bd[k]
        den = [1.0, -np.trace(A), np.linalg.det(A)]
        num = [0.0, B[0], A[0, 1] * B[1] - A[1, 1] * B[0]]
        out += d.c[axis, k] * d.b[k, axis] * lfilter(num, den, v, axis=0)
    out[1:] += d.d[axis, axis] * v[:-1]
    return out


def fit_axis(design: ModalModel, ex: TriangleExperiment, w: np.ndarray, axis: int, amp_gain: float,
             operators: int, hold_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
    """Thresholds, weights, creep time constants and fractions of one axis, and the fit error.

    Parameters
    ----------
    design : the design model (per tube volt): its dynamics ``G``.
    ex : the experiment played on ``axis``.
    w : (N,) what the sensor measured on ``axis`` (m), ``w[n]`` before ``u[n]`` acts.
    axis : 0 (x) or 1 (y).
    amp_gain : tube volts per commanded volt.
    operators : play operators, the linear one included.
    hold_s : the hold's length (s), for the creep grid.
    """
    from scipy.optimize import nnls

    Ts = ex.Ts
    ut = ex.u * amp_gain  # tube volts
    r = np.arange(operators) / operators * ex.amplitude_v * amp_gain
    Z = play_states(ut, r)
    taus = creep_taus(hold_s)
    hold = slice(ex.hold_start, ex.triangle_start)
    tri = slice(ex.triangle_start, ut.size)
    v = ut
    creep = Creep(taus, np.zeros((2, taus.size)))
    p = np.zeros(operators)
    for _ in range(2):
        basis = np.column_stack([v, creep_states(v, creep, Ts)])
        B, _ = nnls(_response(design, basis, axis, Ts)[hold], w[hold])
        if B[0] <= 0:
            raise ConfigError("backend", "the hold did not move the tube: no creep to fit (is the plant "
                              "connected?)")
        f = np.zeros((2, taus.size))
        f[axis] = B[1:] / B[0]
        creep = Creep(taus, f)
        cols = np.column_stack([creep_output(Z[:, i], creep, Ts, axis) for i in range(operators)])
        A = _response(design, cols, axis, Ts)
        p, _ = nnls(A[tri], w[tri])
        if p[0] <= 0:
            raise ConfigError("backend", "the fitted linear weight is 0: the measured loop is not a "
                              "hysteresis loop the inverse can undo")
        v = Z @ p
    resid = A[tri] @ p - w[tri]
    err = float(np.sqrt(np.mean(resid**2)) / np.ptp(w[tri]))
    return r, p, taus, creep.fraction[axis], err


def _play(scanner: ScannerConfig, design: ModalModel, driver_factory, table: np.ndarray, Ts: float,
          clock: str) -> np.ndarray:
    """Play ``table`` (N, 2) open loop through a fresh driver; the measured ``w`` (N, 2)."""
    out, rec = play_table(scanner, design, driver_factory, table, Ts, clock)
    if out.reason != "done":
        raise RunStopped("hysteresis", out)  # ramped to 0 V: a fault, not bad input
    return rec["w"][: table.shape[0]].copy()


def identify_hysteresis(scanner: ScannerConfig, design: ModalModel, driver_factory, rate_hz: float = 5000.0,
                        clock: str = "lockstep", operators: int = 12, hold_s: float = 10.0,
                        **experiment: Any) -> HysteresisFit:
    """Identify each axis's hysteresis and creep through the driver; the design model carrying them.

    Parameters
    ----------
    scanner : the scanner (range, sensor, DAC, backend, loop).
    design : the design model whose dynamics the fit uses and the result carries.
    driver_factory : ``(RunSetup, Ts) -> Driver``, as for a job.
    rate_hz : the sampling rate of the experiment.
    clock : ``lockstep`` or ``realtime``.
    operators : play operators per axis, the linear one included.
    hold_s : the hold that shows the creep (s).
    **experiment : ``triangle_hz``, ``periods``, ``ramp_s``, ``amplitude_frac`` of
        :func:`triangle_experiment`.
    """
    t0 = time.perf_counter()
    ex = triangle_experiment(scanner, rate_hz, hold_s=hold_s, **experiment)
    g = scanner.amp_gain
    R, P, F, errs, widths = [], [], [], [], []
    taus = creep_taus(hold_s)
    for axis in range(2):
        table = np.zeros((ex.u.size, 2))
        table[:, axis] = ex.u
        log.info("identify --hysteresis: axis %s, %.1f s of plant time", "xy"[axis], ex.u.size * ex.Ts)
        w = _play(scanner, design, driver_factory, table, ex.Ts, clock)
        r, p, taus, f, err = fit_axis(design, ex, w[:, axis], axis, g, operators, hold_s)
        R.append(r)
        P.append(p)
        F.append(f)
        errs.append(err)
        widths.append(major_loop_width(r, p, ex.amplitude_v * g))
        log.info("identify --hysteresis: axis %s: loop width %.2f %%, creep %.2f %%, fit error %.3g",
                 "xy"[axis], 100 * widths[-1], 100 * float(np.sum(f)), err)
    hyst = Hysteresis(np.array(R), np.array(P))
    creep = Creep(taus, np.array(F))
    model = design.with_nonlinearity(hyst, creep)
    model.meta.update({"hysteresis_identified": True, "hysteresis_rate_hz": rate_hz,
                       "hysteresis_amplitude_v": ex.amplitude_v, "hysteresis_fit_error": errs,
                       "hysteresis_scanner": str(scanner.path)})
    return HysteresisFit(model, (errs[0], errs[1]), (widths[0], widths[1]), ex.amplitude_v,
                         2 * ex.u.size * ex.Ts, time.perf_counter() - t0)
