"""One identification experiment through the driver: excite, measure, estimate, fit.

The excitation is played by the same loop that plays every job
(:func:`scanctl.runtime.run.play_table`: a :class:`scanctl.runtime.loop.ControlLoop`, feedback
off, lockstep or realtime as the scanner says), so it goes through the real path to the tube:
DAC, amplifier, the tube, the sensor and its ADC, and ends with the ramp to 0 V. What is
identified is that chain, from commanded volts to measured metres; the model is stored per
*tube* volt (divided by ``dac.amp_gain``), as the FE design models are.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from plant_sim.modal import ModalModel
from plant_sim.schema import ConfigError
from plant_sim.zoh import simulate
from scanctl.config.scanner import ScannerConfig
from scanctl.identify.excitation import Multisine, multisine, schedule
from scanctl.identify.fit import ModalFit, fit_modal_model
from scanctl.identify.frf import Frf, estimate_frf
from scanctl.identify.validate import Verdict, stamp, validate
from scanctl.planning.hysteresis_inverse import inverse
from scanctl.runtime.hooks import RunHooks, RunStopped
from scanctl.runtime.run import play_table

log = logging.getLogger(__name__)

__all__ = ["Experiment", "Identified", "design_experiment", "aliased_modes", "identify"]



@dataclass(frozen=True)
class Experiment:
    """What is played: the multisine, its amplitude per bin (commanded V) and the schedule."""

    ms: Multisine
    amplitude_v: float
    settle_periods: int
    periods: int
    Ts: float
    table: np.ndarray  # (N, 2) commanded volts
    predicted_peak_m: float
    max_amplitude_v: float = float("inf")  # the most the amplifier's range and slew allow


@dataclass(frozen=True)
class Identified:
    """The outcome: the fitted model (``None``: not fitted, the experiment was refused before, its
    verdict says why), the FRF it was fitted to, and the costs."""

    fit: ModalFit | None
    frf: Frf | None
    experiment: Experiment
    plant_time_s: float
    wall_s: float
    verdict: Verdict | None = None


def design_experiment(design: ModalModel, scanner: ScannerConfig, rate_hz: float, period: int = 32768,
                      f_max_frac: float = 0.49, settle_periods: int = 2, periods: int = 4,
                      travel_frac: float = 0.1, voltage_frac: float = 0.3,
                      amplitude_v: float | None = None) -> Experiment:
    """A multisine per axis from DC to ``f_max_frac`` × the rate, as strong as the limits allow.

    Parameters
    ----------
    design : the design model (it predicts the response, to size the amplitude).
    scanner : the limits: amplifier range and slew, the ADC range.
    rate_hz : the sampling rate.
    period : samples per multisine period (the frequency resolution is ``rate / period``).
    f_max_frac : the highest bin, as a fraction of the rate: just below Nyquist, so the fit sees
        the modes that alias there (the 25.3 kHz pair at 50 kHz moves the table's error by nm).
    settle_periods : periods dropped while the lightly damped modes settle.
    periods : periods averaged.
    travel_frac : the predicted peak displacement stays below this fraction of the ADC range.
    voltage_frac : the peak voltage stays below this fraction of the range (and so the slew).
    amplitude_v : commanded volts per bin, instead of the sizing above: checked against the
        amplifier's range and slew (``ConfigError`` on ``--amplitude`` beyond them).
    """
    Ts = 1.0 / rate_hz
    k_max = int(f_max_frac * period)
    ms = multisine(period, k_max)
    unit = schedule(ms, 1.0, settle_periods, periods)
    g = scanner.amp_gain
    w_unit = simulate(design.with_input_gain(g), unit, Ts)
    u_peak = np.abs(unit).max()
    slew = np.abs(np.diff(unit, axis=0)).max() * rate_hz * g
    a_max = 0.9 * min(scanner.command_limit_v / u_peak, scanner.slew_v_per_s / slew)
    if amplitude_v is not None:
        if not 0 < amplitude_v <= a_max:
            raise ConfigError("--amplitude", (
                f"{amplitude_v:g} V per bin: at most {a_max:.4g} V (the multisine's peak is "
                f"{u_peak:.0f} x it, within 90 % of the amplifier's ±{scanner.command_limit_v:g} V and "
                f"{scanner.slew_v_per_s:.3g} V/s)"))
        a = amplitude_v
    else:
        a = min(voltage_frac * scanner.command_limit_v / u_peak,
                travel_frac * scanner.sensor.adc_range_m / np.abs(w_unit).max(),
                voltage_frac * scanner.slew_v_per_s / slew)
    return Experiment(ms, a, settle_periods, periods, Ts, unit * a, float(np.abs(w_unit).max() * a), a_max)


def aliased_modes(design: ModalModel, rate_hz: float, min_participation: float = 1e-3) -> np.ndarray:
    """The design model's frequencies (Hz) above Nyquist that either axis excites and whose
    alias falls inside the band (below 0.9 × Nyquist: a mode just above Nyquist, aliased to the
    band's top, is fitted as well as one in band)."""
    from scanctl.identify.fit import alias
    from scanctl.planning.flatness import relative_participation

    part = relative_participation(design)
    inside = np.array([alias(f, rate_hz)[0] < 0.45 * rate_hz for f in design.f_hz], bool)
    return design.f_hz[(design.f_hz > rate_hz / 2) & (part >= min_participation) & inside]


LATE_MAX = 1e-3  # real time: an experiment with more of its ticks late than this is refused


def late_verdict(verdict: Verdict, late: int, ticks: int) -> Verdict:
    """``verdict``, refused too when more than :data:`LATE_MAX` of the experiment's ``ticks`` were
    late (real time: each late tick's command reached the tube late, so the excitation played is
    not the one the FRF divides by; a few, at random, average out over the periods)."""
    if late <= LATE_MAX * ticks:
        return verdict
    why = (f"{late} of the experiment's {ticks} ticks ({100 * late / ticks:.2g} %) were late, more than "
           f"{100 * LATE_MAX:g} %: the excitation played was not the one planned")
    return replace(verdict, ok=False, reasons=[*verdict.reasons, why],
                   remedy=verdict.remedy or "identify in lockstep, or in real time on a core of its own "
                                            "(loop.cpu, loop.fifo_priority; docs/realtime.md)")


def identify(scanner: ScannerConfig, design: ModalModel, driver_factory, rate_hz: float = 50_000.0,
             clock: str = "lockstep", hooks: RunHooks | None = None, fit_late: bool = True,
             **experiment: Any) -> Identified:
    """Excite the scanner's tube through its driver and fit a modal model to what it measured.

    Parameters
    ----------
    scanner : the scanner config (limits, sensor, DAC, backend).
    design : the design model (the start of the fit, and the amplitude's prediction).
    driver_factory : ``(RunSetup, Ts) -> Driver``, as for a job (:mod:`scanctl.runtime.backends`).
    rate_hz : the sampling rate of the experiment.
    clock : ``lockstep`` or ``realtime``.
    hooks : the run's hooks (progress, the loop, cancel: :mod:`scanctl.runtime.hooks`), ``None``: none.
    fit_late : fit an experiment with more than :data:`LATE_MAX` of its ticks late, refused anyway
        (``--force`` writes it); false: refuse it unfitted (``fit`` ``None``), at once: a fit of
        what was not the planned excitation costs seconds to a minute and says nothing.
    **experiment : options of :func:`design_experiment`.
    """
    t_wall = time.perf_counter()
    ex = design_experiment(design, scanner, rate_hz, **experiment)
    aliased = aliased_modes(design, rate_hz)
    if aliased.size:
        log.warning("identify: the design model's modes at %s Hz are above Nyquist (%.0f Hz) and alias "
                    "into the band: the fit tries, but identify at the highest rate the driver serves "
                    "(the model is continuous-time: valid for a job at any rate)",
                    ", ".join(f"{f:.0f}" for f in aliased), rate_hz / 2)
    N = ex.table.shape[0]
    log.info("identify: %d-sample multisine periods, %d bins to %.0f Hz, %.3g V per bin, %d + %d "
             "periods per axis: %.2f s of plant time", ex.ms.n, ex.ms.bins.size,
             ex.ms.bins[-1] / (ex.ms.n * ex.Ts), ex.amplitude_v, ex.settle_periods, ex.periods, N * ex.Ts)
    played = inverse(ex.table, design, rate_hz, scanner.amp_gain)  # a known hysteresis: through its inverse
    out, rec = play_table(scanner, design, driver_factory, played, ex.Ts, clock, hooks)  # no job
    if out.reason != "done":
        raise RunStopped("identification", out)  # ramped to 0 V: a fault, not bad input
    w = rec["w"][:N].copy()
    late = int(out.overruns)
    if not fit_late and late > LATE_MAX * N:
        verdict = late_verdict(Verdict(False, float("nan"), float("nan"), [], []), late, N)
        log.info("identify: not fitted, refused: %s", "; ".join(verdict.reasons))
        return Identified(None, None, ex, N * ex.Ts, time.perf_counter() - t_wall, verdict)
    frf = estimate_frf(ex.table, w, ex.ms, ex.settle_periods, ex.periods, ex.Ts)
    frf = frf.scaled(scanner.amp_gain)  # per tube volt
    f_max = frf.f_hz[-1]
    meta = {"identified": True, "rate_hz": rate_hz, "bins": int(frf.f_hz.size),
            "resolution_hz": float(frf.f_hz[0]), "amplitude_v": ex.amplitude_v,
            "periods": ex.periods, "settle_periods": ex.settle_periods, "scanner": str(scanner.path),
            "design_model": str(scanner.design_model_path)}
    fit = fit_modal_model(frf, design, 0.999 * f_max, meta)
    fit.model.meta["fit_error"] = fit.fit_error
    verdict = late_verdict(validate(fit, frf, ex.amplitude_v, ex.max_amplitude_v), late, N)
    fit.model.meta["late_ticks"] = late
    stamp(fit.model.meta, verdict, fit)
    fit = replace(fit, model=fit.model.with_nonlinearity(design.hysteresis, design.creep))  # kept with it
    log.info("identify: fitted %d modes, misfit %.3g x the noise, %s", fit.model.n_modes, fit.misfit,
             "accepted" if verdict.ok else "refused: " + "; ".join(verdict.reasons))
    return Identified(fit, frf, ex, N * ex.Ts, time.perf_counter() - t_wall, verdict)
