"""Flatness-based feedforward planning of a raster job (paper §3) into a FeedforwardTable.

Per axis, with the subsystem of eq. (11), ``D_u`` and ``N`` of eq. (12)–(13) and
``G_res = G_full - G_m`` the static share of the modes not retained:

- reference operator ``W(s) = N(s) + G_res D_u(s)`` (``residual: true``, the truncated modes
  answer quasi-statically to u) or ``W(s) = N(s)`` (``residual: false``, eq. 12 as printed);
- flat output ``y* = (z - κ ż) / G_full``, ``κ = W_1/W_0``, where ``z`` is the smooth raster of
  :mod:`scanctl.planning.raster`. Rest values come from the static gain of the whole modal model
  (paper §3.2: "from the static solution of (10)"); the ``κ ż`` term cancels the constant
  offset ``W_1 v`` that the odd powers of a damped design leave on constant-velocity ramps,
  so that ``w_ref = z`` exactly on the tracking sections (with ζ = 0, κ = 0);
- ``u_ff = D_u(d/dt) y*`` (eq. 13) evaluated at ``t_n + Ts/2`` (half-sample ZOH compensation),
  ``w_ref = W(d/dt) y*`` at ``t_n``.

Both are linear combinations of ``z`` and its derivatives, which the tracks evaluate exactly.
If a plan exceeds the amplifier range or slew rate the transition (or the approach) is
lengthened and the plan redone; if none fits, a :class:`ConfigError` gives the numbers.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.polynomial import polynomial as P

from plant_sim.modal import ModalModel
from plant_sim.schema import ConfigError
from scanctl.config.job import Job
from scanctl.config.scanner import ScannerConfig
from scanctl.planning.coupling import coupling_correction
from scanctl.planning.flatness import AxisSubsystem, apply, axis_subsystem
from scanctl.planning.raster import APPROACH_KINDS, Raster, Track, Window, build_raster
from scanctl.planning.smoothstep import SmoothStep, make_step
from scanctl.planning.table import FeedforwardTable

__all__ = ["AXES", "MIN_TRANSITION_SAMPLES", "APPROACH_MAX_S", "GROWTH", "AxisPlan", "axis_plan",
           "resolve_damped", "model_hash", "step_voltage", "axis_plans", "precheck", "plan"]

AXES = ("x", "y")
MIN_TRANSITION_SAMPLES = 25  # below this the plan is sampling-limited (measured: below 0.5 ms at 50 kHz)
APPROACH_MAX_S = 1.0  # longest approach/return the limit iteration will try
GROWTH = 1.15  # transition lengthening factor per limit iteration


@dataclass(frozen=True)
class AxisPlan:
    """Operators of one axis: ``u = u_poly(s) z`` and ``w_ref = w_poly(s) z``."""

    sub: AxisSubsystem
    u_poly: np.ndarray
    w_poly: np.ndarray
    kappa: float
    residual: bool

    @property
    def order(self) -> int:
        """Highest derivative of z needed."""
        return max(self.u_poly.size, self.w_poly.size) - 1


def axis_plan(sub: AxisSubsystem, residual: bool = True, lead_s: float = 0.0) -> AxisPlan:
    """Combine eq. (12)–(13) with the static scaling and ramp correction into two polynomials.

    Parameters
    ----------
    sub : the axis subsystem (eq. 11).
    residual : the modes not retained answer quasi-statically (``G_res``).
    lead_s : ``u`` gets ``lead_s u'`` more (s; see :func:`axis_plans`), 0: none.
    """
    w = sub.n_w()
    u = sub.d_u()
    if residual:
        w = P.polyadd(w, sub.residual_gain * u)
        u = P.polyadd(u, lead_s * P.polymulx(u))
    kappa = float(w[1] / w[0]) if w.size > 1 else 0.0
    flat = np.array([1.0, -kappa]) / sub.static_gain_full  # y* = flat(s) z
    return AxisPlan(sub, P.polymul(u, flat), P.polymul(w, flat), kappa, residual)


def resolve_damped(setting: bool | str, model: ModalModel) -> bool:
    """``auto``: damped design when the design model carries modal damping."""
    if setting == "auto":
        return bool(np.any(np.asarray(model.zeta) > 0))
    return bool(setting)


def model_hash(model: ModalModel) -> str:
    """The model's ``config_hash`` (FE cache identity), else a sha256 of its arrays (16 hex); a
    model carrying a hysteresis or creep compensator gets ``+`` and 8 hex of those arrays, so a
    table or a learned table made without the compensator is not taken for one made with it."""
    h = model.meta.get("config_hash")
    if not (isinstance(h, str) and h):
        sha = hashlib.sha256()
        for a in (model.omega_rad_s, model.b, model.c, model.zeta, model.d_static):
            sha.update(np.ascontiguousarray(a, float).tobytes())
        sha.update(",".join(model.axis).encode())
        h = sha.hexdigest()[:16]
    if model.linear:
        return h
    sha = hashlib.sha256()
    if model.hysteresis is not None:
        for a in (model.hysteresis.thresholds_v, model.hysteresis.weights):
            sha.update(np.ascontiguousarray(a, float).tobytes())
    if model.creep is not None:
        for a in (model.creep.tau_s, model.creep.fraction):
            sha.update(b"creep" + np.ascontiguousarray(a, float).tobytes())
    return f"{h}+{sha.hexdigest()[:8]}"


def step_voltage(ap: AxisPlan, step: SmoothStep, delta_w: float, duration_s: float,
                 t: np.ndarray, half_sample: float = 0.0) -> np.ndarray:
    """``u(t + half_sample)`` of one rest-to-rest output step ``0 -> delta_w`` starting at t = 0."""
    track = Track(0.0, [Window(0.0, duration_s, 0.0, 0.0, dpos=delta_w)])
    return apply(ap.u_poly, track.evaluate(np.asarray(t) + half_sample, ap.u_poly.size - 1, step))


def _raster(job: Job, T: float, Ta: float) -> Raster:
    s = job.scan
    return build_raster(s.path_range(T), s.center, s.lines, s.fast_axis_hz, T, Ta)


def _default_approach(job: Job, T: float) -> float:
    """Approach/return duration: as asked, else the longer of one line and 10 transitions."""
    return job.scan.approach_s if job.scan.approach_s is not None else max(job.scan.line_s, 10 * T)


def _cause(plan: AxisPlan, need_v: float, limit_v: float) -> str:
    """Why a rest voltage is out of reach, when the model says: a first mode that is a closely
    split pair (within 1 %) whose contributions to the static gain nearly cancel (under 30 % of
    their sum) is a model that split one resonance into opposing modes (a fit of another tube),
    not a tube; empty otherwise (or when the voltage is within the range)."""
    sub = plan.sub
    if sub.m < 2 or need_v <= limit_v or sub.omega[1] > 1.01 * sub.omega[0]:
        return ""
    parts = sub.c[:2] * sub.b[:2] / sub.omega[:2] ** 2
    if abs(parts.sum()) >= 0.3 * np.abs(parts).sum():
        return ""
    f = sub.omega[:2] / (2 * np.pi)
    return (f"; the design model's first mode is a closely split pair ({f[0]:.2f} and {f[1]:.2f} Hz) whose "
            f"{sub.axis} contributions cancel to {100 * abs(parts.sum()) / np.abs(parts).sum():.0f} % of "
            f"their sum, so its static gain is far too low: the model does not describe a tube (identify "
            f"it again, e.g. scanctl commission), no transition or range fixes this")


def _static_checks(job: Job, plans: dict[str, AxisPlan], scanner: ScannerConfig) -> None:
    """Limits that no transition time can fix: rest voltages and the fast-axis ramp slope."""
    s = job.scan
    path = s.path_range(s.transition_s)
    for i, ax in enumerate(AXES):
        g = plans[ax].sub.static_gain_full
        reach = abs(s.center[i]) + 0.5 * path[i]
        need = reach / abs(g)
        if need > scanner.limit_v and ax == "y" and s.range_mode == "image" and path[1] > s.range[1]:
            raise ConfigError("scan.range", (
                f"the {1e6 * s.range[1]:.4g} µm image's y turnarounds reach {1e6 * reach:.4g} µm from "
                f"rest and need {need:.1f} V at the static gain {abs(g) * 1e6:.4g} µm/V, beyond the "
                f"amplifier's ±{scanner.limit_v:g} V with {s.transition_s * 1e3:.4g} ms transitions: "
                f"ask a smaller range, shorter transitions, or range_mode: path"
                + _cause(plans[ax], need, scanner.limit_v)))
        if need > scanner.limit_v:
            fld = "scan.center" if abs(s.center[i]) / abs(g) > scanner.limit_v else "scan.range"
            raise ConfigError(fld, f"the {ax} edge at {reach * 1e6:.3g} µm from rest needs "
                              f"{need:.1f} V at the static gain {abs(g) * 1e6:.4g} µm/V, beyond the "
                              f"amplifier's ±{scanner.limit_v:g} V"
                              + _cause(plans[ax], need, scanner.limit_v))
    ramp = s.path_range(s.transition_s)[1] / s.line_s / abs(plans["y"].sub.static_gain_full)
    if ramp > scanner.slew_v_per_s:
        raise ConfigError("scan.fast_axis_hz", f"the y ramp alone needs {ramp:.3g} V/s, beyond "
                          f"the amplifier slew rate {scanner.slew_v_per_s:.3g} V/s")


@dataclass
class _Check:
    peak: np.ndarray  # (2,) V
    slew: np.ndarray  # (2,) V/s
    scan_bad: bool
    approach_bad: bool


def _check(u: np.ndarray, kinds: np.ndarray, rate: float, scanner: ScannerConfig) -> _Check:
    """Amplifier range and slew rate (sample-to-sample, from and back to 0 V)."""
    over = np.abs(u) > scanner.limit_v
    du = np.abs(np.diff(u, axis=0, prepend=0.0, append=0.0)) * rate  # (N+1, 2)
    fast = du > scanner.slew_v_per_s
    bad = over | fast[:-1] | fast[1:]  # a slew step blames both of its samples
    in_approach = np.isin(kinds, APPROACH_KINDS)
    return _Check(np.abs(u).max(axis=0), du.max(axis=0),
                  bool(np.any(bad & ~in_approach)), bool(np.any(bad & in_approach)))


def _reference(plans: dict[str, AxisPlan], tracks: tuple[Track, Track], t: np.ndarray,
               step: SmoothStep) -> np.ndarray:
    """(N, 2) ``w_ref = W(d/dt) y*`` of both axes at the ticks ``t``."""
    return np.stack([apply(plans[ax].w_poly, tr.evaluate(t, plans[ax].order, step))
                     for ax, tr in zip(AXES, tracks, strict=True)], axis=1)


def _active_range(w_des: np.ndarray, active: np.ndarray) -> dict[str, float]:
    """Full span (x, y) of the desired raster on the constant-velocity samples: the image (m)."""
    w = w_des[active]
    span = w.max(axis=0) - w.min(axis=0) if w.size else np.zeros(2)
    return dict(zip(AXES, map(float, span), strict=True))


def _excursion(job: Job, raster: Raster, t: np.ndarray, w_ref: np.ndarray,
               kinds: tuple[str, ...] | None = None) -> np.ndarray:
    """Largest distance (x, y) of the planned output ``w_ref`` from the scan centre (m): while
    scanning (the approach and return left out; the run-up starts from rest at the sharp corner),
    or only within the windows of ``kinds`` (e.g. ``("reversal",)``: the turnarounds)."""
    out = np.zeros(2)
    scan = (t >= raster.t0 - raster.transition_s) & (t <= raster.t0 + raster.lines * raster.line_s
                                                      + raster.transition_s)
    for i, tr in enumerate((raster.x, raster.y)):
        k = tr.kinds(t)
        sel = scan & (~np.isin(k, APPROACH_KINDS) if kinds is None else np.isin(k, kinds))
        out[i] = np.abs(w_ref[sel, i] - job.scan.center[i]).max(initial=0.0)
    return out


def _sampling_warnings(job: Job, plans: dict[str, AxisPlan], T: float) -> list[str]:
    """Where sampling, not the model, limits the plan.

    A transition of fewer than 25 samples; a retained mode with ``ω·T ≫ 1`` to the point
    ``ω·T > T/Ts``, i.e. ``ω·Ts > 1``: its period is under 2π samples, so the half-sample
    compensated ZOH cannot realise its compensation (the aliases at ``ωs ± ω`` dominate).
    """
    rate = job.control.rate_hz
    out = []
    n_t = T * rate
    if n_t < MIN_TRANSITION_SAMPLES:
        out.append(f"transition of {T * 1e3:.3g} ms spans only {n_t:.1f} samples at {rate:g} Hz "
                   f"(< {MIN_TRANSITION_SAMPLES}): the plan is limited by sampling, not by the model")
    for ax in AXES:
        sub = plans[ax].sub
        for k, w in enumerate(sub.omega):
            if w / rate > 1.0:
                out.append(
                    f"retained {ax} mode {k + 1} ({w / (2 * math.pi):.0f} Hz) has ω·T = {w * T:.0f} "
                    f"≫ 1 and ω·Ts = {w / rate:.2f} > 1: the ZOH at {rate:g} Hz cannot shape its "
                    f"response; the plan is limited by sampling, not by the model")
    return out


_PLANS_CACHE: dict[tuple, dict[str, AxisPlan]] = {}


def axis_plans(model: ModalModel, modes: int, damped: bool, residual: bool, Ts: float = 0.0
               ) -> dict[str, AxisPlan]:
    """Both axes' operators, memoised per model and settings (a model never changes in place).

    With ``Ts`` the residual static compliance ``D`` (:attr:`ModalModel.d_static`) gets its ZOH
    correction: ``D`` answers at once to the sample held *before* a tick, ``Ts/2`` behind the
    ``t + Ts/2`` at which u is evaluated, so u leads by ``(D / G_full) Ts/2`` (on a ramp this
    cancels ``D u' Ts/2``: 0.27 nm on the paper raster's y at 50 kHz). The retained and the
    other modelled modes are dynamic and handled by the plan itself.
    """
    key = (id(model), model_hash(model), modes, damped, residual, Ts)
    if key not in _PLANS_CACHE:
        if len(_PLANS_CACHE) > 64:
            _PLANS_CACHE.clear()
        out = {}
        for i, ax in enumerate(AXES):
            sub = axis_subsystem(model, ax, modes, damped=damped)
            out[ax] = axis_plan(sub, residual, model.d_static[i, i] / sub.static_gain_full * 0.5 * Ts)
        _PLANS_CACHE[key] = out
    return _PLANS_CACHE[key]


def precheck(job: Job, scanner: ScannerConfig, model: ModalModel) -> None:
    """The checks that need no table (a model able to give the subsystems, rest voltages, the
    fast-axis slope against the slew rate): cheap enough to run when a job is submitted."""
    if not job.scan.is_raster:
        from scanctl.planning.pattern_planner import pattern_precheck

        return pattern_precheck(job, scanner, model)
    pl = job.planner
    plans = axis_plans(model, pl.modes, resolve_damped(pl.damped, model), pl.residual)
    make_step(pl.step, pl.sigma, pl.modes)
    _static_checks(job, plans, scanner)


def plan(job: Job, scanner: ScannerConfig, model: ModalModel) -> FeedforwardTable:
    """Plan the feedforward table of a raster job on the *design* model.

    Parameters
    ----------
    job : Job
    scanner : ScannerConfig
        Amplifier limits (``limit_v``, ``slew_v_per_s``).
    model : ModalModel
        The design model (never the plant).

    Returns
    -------
    FeedforwardTable
        ``meta`` holds the transition and approach used, planner settings, peaks, warnings.

    Raises
    ------
    ConfigError
        ``planner.modes`` for a model that cannot give the subsystem; ``scan.range``,
        ``scan.center``, ``scan.fast_axis_hz``, ``scan.transition_s`` or ``scan.approach_s``
        with the numbers when no plan fits the amplifier.

    A spiral, Lissajous, cycloid or user path (``scan.pattern``) is planned by
    :func:`scanctl.planning.pattern_planner.plan_pattern` instead.
    """
    if not job.scan.is_raster:
        from scanctl.planning.pattern_planner import plan_pattern

        return plan_pattern(job, scanner, model)
    pl = job.planner
    damped = resolve_damped(pl.damped, model)
    rate = job.control.rate_hz
    Ts = 1.0 / rate
    plans = axis_plans(model, pl.modes, damped, pl.residual, Ts)
    step = make_step(pl.step, pl.sigma, pl.modes)
    _static_checks(job, plans, scanner)

    T_req = job.scan.transition_s
    T_max = max(T_req, job.scan.line_s - 2 * Ts)  # keep pixels in every line
    T, Ta = T_req, _default_approach(job, T_req)
    iterations = 0
    while True:
        raster = _raster(job, T, Ta)
        n = int(math.ceil(raster.duration_s * rate - 1e-9)) + 1
        t = np.arange(n) * Ts
        th = t + 0.5 * Ts
        tracks = (raster.x, raster.y)
        u = np.stack([apply(plans[ax].u_poly, tr.evaluate(th, plans[ax].order, step))
                      for ax, tr in zip(AXES, tracks, strict=True)], axis=1)
        w_ref, coupling_info = None, None
        if pl.coupling:  # the limits hold for the table that is played: the corrected one
            w_ref = _reference(plans, tracks, t, step)
            u, coupling_info = coupling_correction(model, Ts, u, w_ref)
        kinds = np.stack([tr.kinds(th) for tr in tracks], axis=1)
        chk = _check(u, kinds, rate, scanner)
        if not (chk.scan_bad or chk.approach_bad):
            break
        iterations += 1
        if chk.scan_bad:
            reach_v = (abs(job.scan.center[1]) + 0.5 * job.scan.path_range(T)[1]) / abs(
                plans["y"].sub.static_gain_full)
            if job.scan.range_mode == "image" and reach_v > scanner.limit_v:
                # the y run-up starts from rest at the sharp corner: no transition gets it closer,
                # and a longer one only pushes an image's corners further out
                ex = _excursion(job, raster, t, _reference(plans, tracks, t, step))
                done = (f" (the planner lengthened them from {T_req * 1e3:.4g} ms to fit the slew: "
                        f"shorter ones do not fit)" if T > T_req else "")
                advice = "a smaller range or range_mode: path" if T > T_req else \
                    "a smaller range, shorter transitions, or range_mode: path"
                raise ConfigError("scan.range", (
                    f"the {1e6 * job.scan.range[1]:.4g} µm image's y turnarounds reach "
                    f"{1e6 * ex[1]:.4g} µm from the centre and need {reach_v:.1f} V, beyond "
                    f"the amplifier's ±{scanner.limit_v:g} V with {T * 1e3:.4g} ms transitions{done}: "
                    f"ask {advice}" + _cause(plans["y"], reach_v, scanner.limit_v)))
            if T >= T_max:
                raise ConfigError("scan.transition_s", (
                    f"no transition up to {T_max * 1e3:.4g} ms (the longest that leaves pixels in a "
                    f"{job.scan.line_s * 1e3:.4g} ms line; the planner lengthened them from "
                    f"{T_req * 1e3:.4g} ms already) fits the amplifier: there the plan needs "
                    f"{chk.peak.max():.1f} V peak (limit ±{scanner.limit_v:g} V) and "
                    f"{chk.slew.max():.3g} V/s (limit {scanner.slew_v_per_s:.3g} V/s): ask a "
                    f"smaller range or a slower fast axis"
                    + _cause(plans["y"], float(chk.peak.max()), scanner.limit_v)))
            T = min(T * GROWTH, T_max)
            if job.scan.approach_s is None:
                Ta = max(Ta, _default_approach(job, T))
        if chk.approach_bad:
            if Ta >= APPROACH_MAX_S:
                raise ConfigError("scan.approach_s", (
                    f"even a {Ta:g} s approach needs {chk.peak.max():.1f} V peak / "
                    f"{chk.slew.max():.3g} V/s (limits ±{scanner.limit_v:g} V, "
                    f"{scanner.slew_v_per_s:.3g} V/s)"))
            Ta = min(Ta * 1.5, APPROACH_MAX_S)


    if w_ref is None:
        w_ref = _reference(plans, tracks, t, step)
    w_des = np.stack([tr.ideal(t, step) for tr in tracks], axis=1)
    gains = np.array([plans[ax].sub.static_gain_full for ax in AXES])
    u_unc = np.stack([tr.ideal(th, step) for tr in tracks], axis=1) / gains
    # planned, and checked against the amplifier, in the tube's volts; the table holds what the
    # DAC must be commanded, through the amplifier's gain
    amp = scanner.amp_gain

    warnings = []
    if T > T_req:
        warnings.append(f"transition lengthened from {T_req * 1e3:.4g} ms to {T * 1e3:.4g} ms to "
                        f"fit the amplifier (±{scanner.limit_v:g} V, {scanner.slew_v_per_s:.3g} V/s)")
    notes = _sampling_warnings(job, plans, T)
    unc_peak = np.abs(u_unc).max(axis=0)
    meta: dict[str, Any] = {
        "transition_s": T,
        "transition_s_requested": T_req,
        "approach_s": Ta,
        "limit_iterations": iterations,
        "line_s": raster.line_s,
        "lines": raster.lines,
        "t0_s": raster.t0,
        "x_positions_m": raster.x_positions.tolist(),
        "v_fast_m_per_s": job.scan.path_range(T)[1] / raster.line_s,
        "range_mode": job.scan.range_mode,
        "active_range_m": _active_range(w_des, raster.active(t)),
        "peak_excursion_m": dict(zip(AXES, map(float, _excursion(job, raster, t, w_ref)), strict=True)),
        "turnaround_peak_m": float(_excursion(job, raster, t, w_ref, ("reversal",))[1]),
        "mode": job.control.mode,
        "planner": {"modes": pl.modes, "sigma": pl.sigma, "step": pl.step, "damped": damped,
                    "residual": pl.residual, "coupling": pl.coupling},
        "coupling": coupling_info,
        "axes": {ax: {"modes_hz": (plans[ax].sub.omega / (2 * math.pi)).tolist(),
                      "static_gain_full_m_per_v": plans[ax].sub.static_gain_full,
                      "static_gain_truncated_m_per_v": plans[ax].sub.static_gain,
                      "kappa_s": plans[ax].kappa} for ax in AXES},
        "u_peak_v": dict(zip(AXES, map(float, chk.peak), strict=True)),  # at the tube
        "u_unc_peak_v": dict(zip(AXES, map(float, unc_peak), strict=True)),
        "slew_peak_v_per_s": dict(zip(AXES, map(float, chk.slew), strict=True)),
        "limits": {"limit_v": scanner.limit_v, "slew_v_per_s": scanner.slew_v_per_s},
        "scanner": scanner.name,
        "design_model": str(scanner.design_model_path),
        "job": job.to_dict(),
        "warnings": warnings,
        "notes": notes,
    }
    meta["amp_gain"] = amp
    return FeedforwardTable(t, u / amp, w_ref, w_des, u_unc / amp, raster.active(t), raster.line_index(t),
                            rate, job.hash(), model_hash(model), meta)
