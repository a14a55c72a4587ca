"""Smooth non-raster scan patterns in closed form, and their flat entry from and exit to rest.

A pattern is ``p(t)`` (m, about the scan centre) on its imaging interval ``[0, T]``, given by a
formula that stays valid (analytic) a little before 0 and after ``T``:

- **spiral**, constant angular velocity (Mahmood & Moheimani, IEEE T-Nano 10:203, 2011):
  ``r = R t / T``, ``θ = 2π f t``; constant linear velocity (Bazaei, Yong & Moheimani, IEEE/ASME
  TMECH 21:1430, 2016): ``r² = r0² + (R² - r0²) t / T`` and ``θ = 2 v (r - r0) / c`` with
  ``c = (R² - r0²)/T`` (then ``r θ' = v``, an Archimedean spiral of pitch ``π c / v``);
- **Lissajous** (Tuma et al., IEEE/ASME TMECH 18:1679, 2013): ``x = R_x/2 sin(2π f_x t + φ)``,
  ``y = R_y/2 sin(2π f_y t)``;
- **cycloid** (Yong, Bazaei & Moheimani, IEEE/ASME TMECH 2014): a circle of radius ``r`` at
  ``f`` whose centre drifts along x across the frame, ``x = R_x (t/T - 1/2) + r cos 2π f t``,
  ``y = r sin 2π f t``.

Entry and exit (:func:`sample_pattern`) blend the pattern with rest by the planner's smooth step
Ψ (the Gevrey step of eq. 14): ``w = c + Ψ((t + T_e)/T_e) p(t)`` before the imaging interval,
``w = c + (1 - Ψ((t - T)/T_e)) p(t)`` after it (``c`` the centre, reached from 0 by the same
blend). Every derivative of Ψ vanishes at both ends of its window, so ``w`` and all its
derivatives are 0 at rest and equal ``p``'s at the imaging interval's ends: no jump anywhere.

A user's path has no formula to continue (a spline's end cubic runs away), so it is entered
instead by a rest-to-rest move ``Ψ`` to its first point and a speed-up: the path is played at
its own time ``σ(t)`` with ``σ' = Ψ((t - t_a)/T_e)`` rising from 0 to 1 (at rest, every
derivative of ``w = p(σ)`` is 0; at full speed they are ``p``'s), which takes up the path's first
``T_e/2``; the exit mirrors it. The imaging interval is what is played at full speed.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from plant_sim.schema import ConfigError
from scanctl.config.job import Job
from scanctl.planning.smoothstep import SmoothStep

__all__ = ["PatternPath", "SampledPattern", "pattern_path", "sample_pattern"]


@dataclass(frozen=True)
class PatternPath:
    """A pattern: ``fn(t) -> (N, 2)`` about the centre on ``[0, imaging_s]`` (and its continuation)."""

    name: str
    imaging_s: float
    base_hz: float  # every tone is a whole multiple of it (the revolution rate, Lissajous' f0)
    tones_hz: tuple[float, ...]
    fn: Callable[[np.ndarray], np.ndarray]
    entry_limit_s: float = math.inf  # longest entry the continuation is valid for
    field: str = "scan"  # the job field to name in refusals of its size or speed
    warp: bool = False  # no continuation (a user's samples): enter by a move and a speed-up


def _spiral(job: Job) -> PatternPath:
    sp, s = job.spiral, job.scan
    R, r0, T, f = sp.radius(s), sp.inner(s), sp.imaging_s(s), sp.frequency_hz
    if sp.velocity == "angular":
        def fn(t):
            r, th = R * t / T, 2 * np.pi * f * t
            return np.stack([r * np.cos(th), r * np.sin(th)], axis=1)
        return PatternPath("spiral", T, f, sp.tones_hz(s), fn, field="spiral")
    if not r0 < R:
        raise ConfigError("spiral.inner_radius_m", f"{r0:g} m is not inside the radius {R:g} m")
    c, v = (R**2 - r0**2) / T, 2 * np.pi * f * R

    def fn_linear(t):
        r = np.sqrt(np.maximum(r0**2 + c * t, 0.0))
        th = 2 * v * (r - r0) / c
        return np.stack([r * np.cos(th), r * np.sin(th)], axis=1)
    # r² > r0²/2 before the start (the angular rate stays within √2 of the innermost turn's)
    return PatternPath("spiral", T, f, sp.tones_hz(s), fn_linear, 0.5 * r0**2 / c, field="spiral")


def _lissajous(job: Job) -> PatternPath:
    li, s = job.lissajous, job.scan
    fx, fy = li.tones_hz()
    ax, ay = 0.5 * s.range[0], 0.5 * s.range[1]
    ph = math.radians(li.phase_deg)

    def fn(t):
        return np.stack([ax * np.sin(2 * np.pi * fx * t + ph), ay * np.sin(2 * np.pi * fy * t)], axis=1)
    return PatternPath("lissajous", li.imaging_s(), li.base_hz(), (fx, fy), fn, field="lissajous")


def _cycloid(job: Job) -> PatternPath:
    cy, s = job.cycloid, job.scan
    r, T, f, Rx = cy.radius(s), cy.imaging_s(s), cy.frequency_hz, s.range[0]

    def fn(t):
        th = 2 * np.pi * f * t
        return np.stack([Rx * (t / T - 0.5) + r * np.cos(th), r * np.sin(th)], axis=1)
    return PatternPath("cycloid", T, f, (f,), fn, field="cycloid")


def pattern_path(job: Job) -> PatternPath:
    """The closed-form pattern of a job's ``scan.pattern`` (not the raster, not a user path)."""
    return {"spiral": _spiral, "lissajous": _lissajous, "cycloid": _cycloid}[job.scan.pattern](job)


@dataclass(frozen=True)
class SampledPattern:
    """A pattern on the control ticks, with rest before and after (SI)."""

    t: np.ndarray  # (N,) s
    w_des: np.ndarray  # (N, 2) m
    active: np.ndarray  # (N,) the imaging interval
    line: np.ndarray  # (N,) base period within the imaging interval, -1 outside
    t0: float  # start of the imaging interval, s
    entry_s: float
    kinds: np.ndarray  # (N,) 0 rest, 1 entry, 2 imaging, 3 exit


def sample_pattern(p: PatternPath, center: tuple[float, float], rate: float, entry_s: float,
                   step: SmoothStep, lead_s: float, tail_s: float,
                   half_sample: float = 0.0) -> SampledPattern:
    """``w_des`` at ``n / rate + half_sample``: rest for ``lead_s``, the entry (``entry_s``), the
    imaging interval, the exit (``entry_s``), rest for ``tail_s``."""
    if p.warp:
        return _sample_warped(p, center, rate, entry_s, step, lead_s, tail_s, half_sample)
    T = p.imaging_s
    t0 = lead_s + entry_s
    n = int(math.ceil((t0 + T + entry_s + tail_s) * rate)) + 1
    t = np.arange(n) / rate
    tau = t + half_sample - t0  # the pattern's own time
    env = np.where(tau < 0, step((tau + entry_s) / entry_s),
                   np.where(tau > T, 1 - step((tau - T) / entry_s), 1.0))
    w = env[:, None] * (p.fn(tau) + np.asarray(center)[None])
    kinds = np.select([tau < -entry_s, tau < 0, tau <= T, tau <= T + entry_s], [0, 1, 2, 3], 0)
    active = kinds == 2
    line = np.where(active, np.minimum(np.floor(tau * p.base_hz), max(math.ceil(T * p.base_hz) - 1, 0)), -1)
    return SampledPattern(t, w, active, line.astype(np.int64), t0, entry_s, kinds)


def _ramp_integral(step: SmoothStep, tau: np.ndarray) -> np.ndarray:
    """``∫_0^τ Ψ`` for any τ (0 before, ``τ - 1/2`` after the window)."""
    inside = step.integral(np.clip(tau, 0.0, 1.0))
    return np.where(tau <= 0, 0.0, np.where(tau >= 1, tau - 0.5, inside))


def _sample_warped(p: PatternPath, center: tuple[float, float], rate: float, entry_s: float,
                   step: SmoothStep, lead_s: float, tail_s: float, half_sample: float) -> SampledPattern:
    """Rest, move to ``p(0)``, speed-up, full speed, slow-down, move back to 0, rest."""
    T, Te = p.imaging_s, entry_s
    if T <= Te:
        raise ConfigError(p.field, f"a {T * 1e3:.4g} ms path is not longer than its {Te * 1e3:.4g} ms "
                          f"speed-up and slow-down: give a longer path or a shorter scan.approach_s")
    a = lead_s + Te  # speed-up starts
    t0 = a + Te  # full speed from here (path time Te/2)
    t1 = t0 + (T - Te)  # slow-down starts (path time T - Te/2)
    end = t1 + Te + Te  # slow-down and the move back
    n = int(math.ceil((end + tail_s) * rate)) + 1
    t = np.arange(n) / rate
    th = t + half_sample
    up = Te * _ramp_integral(step, (th - a) / Te)
    down = Te * (_ramp_integral(step, (th - t1) / Te))
    sigma = np.clip(up - down, 0.0, T)  # path time: speed Ψ up, then 1 - Ψ down (σ = T at the end)
    c = np.asarray(center)[None]
    w = p.fn(sigma) + c
    move_in = step((th - lead_s) / Te)[:, None]
    move_out = 1.0 - step((th - t1 - Te) / Te)[:, None]
    w = np.where((th < a)[:, None], move_in * (p.fn(np.zeros(1)) + c), w)
    w = np.where((th > t1 + Te)[:, None], move_out * (p.fn(np.full(1, T)) + c), w)
    kinds = np.select([th < lead_s, th < t0, th <= t1, th <= end], [0, 1, 2, 3], 0)
    active = kinds == 2
    line = np.where(active, np.minimum(np.floor(sigma * p.base_hz), max(math.ceil(T * p.base_hz) - 1, 0)), -1)
    return SampledPattern(t, w, active, line.astype(np.int64), t0, Te, kinds)
