"""Planning a non-raster job (spiral, Lissajous, cycloid, a user's path) into a FeedforwardTable.

The raster's flat outputs (eq. 11–13) are built for its windows of steps; a smooth pattern is
planned instead by stable inversion of the whole design model over the whole table
(:func:`scanctl.planning.coupling.coupling_correction`: the exact ZOH 2×2 response, x↔y
coupling included, inverted per frequency bin of the zero-padded table; Bayo 1987; Devasia, Chen
& Paden 1996). Starting from the static plan ``u_0 = w_des / G_full`` three passes leave the
design model's output within a small fraction of a nanometre of ``w_des`` (the residual is in
``meta["coupling"]``); ``w_ref`` is the design model's own response to the table, so the 2DOF loop
is silent on the design model.

Checks, as the raster's: before any inversion the pattern's static needs (its farthest point and
its fastest motion over the static gain) against the amplifier's range and slew, naming the
pattern's field; after it, every sample of the table. An entry or exit beyond the limits is
lengthened (×1.5 up to :data:`APPROACH_MAX_S`); the imaging part beyond them is refused with the
sample, its time and the limit.
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np

from plant_sim.modal import ModalModel
from plant_sim.schema import ConfigError
from plant_sim.zoh import simulate
from scanctl.config.job import Job
from scanctl.config.scanner import ScannerConfig
from scanctl.planning.coupling import coupling_correction
from scanctl.planning.patterns import PatternPath, SampledPattern, pattern_path, sample_pattern
from scanctl.planning.smoothstep import make_step
from scanctl.planning.table import FeedforwardTable
from scanctl.planning.userpath import UserPath, read_path, user_pattern

__all__ = ["PASSES", "APPROACH_MAX_S", "ENTRY_PERIODS", "path_of", "pattern_samples", "pattern_precheck",
           "plan_pattern"]

PASSES = 3  # inversion passes: each shrinks the residual by ~1e-3 where G is well conditioned
APPROACH_MAX_S = 1.0  # longest entry/exit the limit iteration tries
ENTRY_PERIODS = 3.0  # default entry: three periods of the slowest tone (at least 2 ms)
LEAD_S, TAIL_S = 1.0e-3, 2.0e-3  # rest before the entry (the non-causal inverse) and after the exit
AXES = ("x", "y")


def path_of(job: Job) -> tuple[PatternPath, UserPath | None]:
    """The job's pattern (and, for ``scan.path``, the file's samples)."""
    if job.scan.pattern == "path":
        up = read_path(job.scan.path)
        return user_pattern(up), up
    return pattern_path(job), None


def _gains(job: Job, model: ModalModel) -> np.ndarray:
    from scanctl.planning.planner import axis_plans, resolve_damped

    pl = job.planner
    plans = axis_plans(model, pl.modes, resolve_damped(pl.damped, model), pl.residual)
    return np.array([plans[ax].sub.static_gain_full for ax in AXES])


def _where(p: PatternPath, up: UserPath | None, tau: float) -> str:
    if up is not None:
        return f"sample {up.sample_at(tau)} of {up.source} (t = {tau * 1e3:.4g} ms)"
    return f"t = {tau * 1e3:.4g} ms into the {p.name}"


def _static_checks(job: Job, p: PatternPath, up: UserPath | None, gains: np.ndarray,
                   scanner: ScannerConfig) -> None:
    """The pattern's farthest point and fastest motion over the static gain, before inverting."""
    rate = job.control.rate_hz
    tau = np.arange(int(math.ceil(p.imaging_s * rate)) + 1) / rate
    if up is not None:
        tau = np.union1d(tau, up.t)
    w = p.fn(tau) + np.asarray(job.scan.center)[None]
    need = np.abs(w) / np.abs(gains)[None]
    i, ax = np.unravel_index(int(np.argmax(need)), need.shape)
    if need[i, ax] > scanner.limit_v:
        raise ConfigError(p.field, f"{_where(p, up, tau[i])}: {AXES[ax]} at {w[i, ax] * 1e6:.4g} µm needs "
                          f"{need[i, ax]:.1f} V at the static gain {abs(gains[ax]) * 1e6:.4g} µm/V, beyond "
                          f"the amplifier's ±{scanner.limit_v:g} V")
    slew = np.abs(np.diff(w, axis=0)) / np.diff(tau)[:, None] / np.abs(gains)[None]
    i, ax = np.unravel_index(int(np.argmax(slew)), slew.shape)
    if slew[i, ax] > scanner.slew_v_per_s:
        raise ConfigError(p.field, f"{_where(p, up, tau[i])}: {AXES[ax]} moves at "
                          f"{abs(w[i + 1, ax] - w[i, ax]) / (tau[i + 1] - tau[i]):.3g} m/s and needs "
                          f"{slew[i, ax]:.3g} V/s, beyond the amplifier's slew rate "
                          f"{scanner.slew_v_per_s:.3g} V/s")


def pattern_precheck(job: Job, scanner: ScannerConfig, model: ModalModel) -> None:
    """The checks that need no inversion (cheap enough when a job is submitted)."""
    pl = job.planner
    make_step(pl.step, pl.sigma, pl.modes)
    p, up = path_of(job)
    _static_checks(job, p, up, _gains(job, model), scanner)


def _default_entry(job: Job, p: PatternPath) -> float:
    if job.scan.approach_s is not None:
        return job.scan.approach_s
    te = min(max(ENTRY_PERIODS / min(p.tones_hz), 2.0e-3), p.entry_limit_s)
    return min(te, 0.25 * p.imaging_s) if p.warp else te


def pattern_samples(job: Job) -> int:
    """Samples of the table :func:`plan_pattern` makes with the default entry and exit (an entry
    lengthened to fit the amplifier adds a few per cent): rest, entry, imaging, exit, rest."""
    p, _ = path_of(job)
    Te = _default_entry(job, p)
    return int(math.ceil((LEAD_S + 2 * Te + p.imaging_s + TAIL_S) * job.control.rate_hz)) + 1


def _first_bad(u: np.ndarray, rate: float, scanner: ScannerConfig, kinds: np.ndarray) -> int | None:
    """The first sample over the range or the slew (from and back to 0 V) while imaging, else the
    first anywhere, or None: a pattern beyond the amplifier also breaks it in its entry, which no
    longer entry cures."""
    du = np.abs(np.diff(u, axis=0, prepend=0.0, append=0.0)) * rate
    bad = np.any(np.abs(u) > scanner.limit_v, axis=1) | np.any(du[:-1] > scanner.slew_v_per_s, axis=1) \
        | np.any(du[1:] > scanner.slew_v_per_s, axis=1)
    hit = np.flatnonzero(bad & (kinds == 2))
    if not hit.size:
        hit = np.flatnonzero(bad)
    return int(hit[0]) if hit.size else None


def _invert(job: Job, model: ModalModel, p: PatternPath, gains: np.ndarray, Te: float
            ) -> tuple[SampledPattern, np.ndarray, dict]:
    pl, rate = job.planner, job.control.rate_hz
    step = make_step(pl.step, pl.sigma, pl.modes)
    sp = sample_pattern(p, job.scan.center, rate, Te, step, LEAD_S, TAIL_S)
    u, info = coupling_correction(model, 1.0 / rate, sp.w_des / gains[None], sp.w_des, passes=PASSES)
    # the last sample acts on no tick of the table (its response is the tick after): the inversion
    # leaves it free, so it is held at the one before (the rest the tail ends in)
    u[-1] = u[-2]
    return sp, u, info


def _limits(job: Job, scanner: ScannerConfig, model: ModalModel, p: PatternPath, up: UserPath | None,
            gains: np.ndarray) -> tuple[SampledPattern, np.ndarray, dict, float, int]:
    """Invert; lengthen the entry and exit while they are beyond the amplifier; refuse the rest."""
    rate = job.control.rate_hz
    Te = _default_entry(job, p)
    for iterations in range(64):
        sp, u, info = _invert(job, model, p, gains, Te)
        n = _first_bad(u, rate, scanner, sp.kinds)
        if n is None:
            return sp, u, info, Te, iterations
        peak, slew = np.abs(u).max(), np.abs(np.diff(u, axis=0)).max() * rate
        lim = f"(limits ±{scanner.limit_v:g} V, {scanner.slew_v_per_s:.3g} V/s)"
        if sp.kinds[n] == 2:
            ax = int(np.argmax(np.abs(u[n])))
            at = _where(p, up, sp.t[n] - sp.t0 + (0.5 * Te if p.warp else 0.0))
            raise ConfigError(p.field, f"{at}, table sample {n}: the inverted "
                              f"plan needs {u[n, ax]:.1f} V on {AXES[ax]} (peak {peak:.1f} V, "
                              f"slew {slew:.3g} V/s) {lim}: ask a smaller size or a lower frequency")
        if Te >= min(APPROACH_MAX_S, p.entry_limit_s):
            raise ConfigError("scan.approach_s", f"even a {Te * 1e3:.4g} ms entry/exit needs {peak:.1f} V "
                              f"peak / {slew:.3g} V/s at table sample {n} {lim}")
        Te = min(Te * 1.5, APPROACH_MAX_S, p.entry_limit_s)
    raise AssertionError("unreachable")  # pragma: no cover


def _signature(job: Job, up: UserPath | None) -> str:
    """What of the pattern's shape in time the loop design depends on (for its cache key)."""
    if up is not None:
        return "path " + job.hash()
    return f"{job.scan.pattern} " + json.dumps(job.to_dict()[job.scan.pattern], sort_keys=True)


def plan_pattern(job: Job, scanner: ScannerConfig, model: ModalModel) -> FeedforwardTable:
    """Plan the feedforward table of a pattern job on the *design* model (see the module).

    Raises
    ------
    ConfigError
        The pattern's section (or ``scan.path``) with the sample and the limit when the pattern
        needs more than the amplifier; ``scan.approach_s`` when no entry fits.
    """
    from scanctl.planning.planner import model_hash

    pl, rate = job.planner, job.control.rate_hz
    Ts = 1.0 / rate
    p, up = path_of(job)
    gains = _gains(job, model)
    _static_checks(job, p, up, gains, scanner)
    sp, u, info, Te, iterations = _limits(job, scanner, model, p, up, gains)
    w_ref = simulate(model, u, Ts)
    step = make_step(pl.step, pl.sigma, pl.modes)
    held = sample_pattern(p, job.scan.center, rate, Te, step, LEAD_S, TAIL_S, 0.5 * Ts)
    u_unc = held.w_des / gains[None]
    meta = _meta(job, scanner, model, p, up, sp, u, u_unc, gains, info, Te, iterations)
    amp = scanner.amp_gain
    return FeedforwardTable(sp.t, u / amp, w_ref, sp.w_des, u_unc / amp, sp.active, sp.line, rate,
                            job.hash(), model_hash(model), meta)


def _meta(job: Job, scanner: ScannerConfig, model: ModalModel, p: PatternPath, up: UserPath | None,
          sp: SampledPattern, u: np.ndarray, u_unc: np.ndarray, gains: np.ndarray, info: dict, Te: float,
          iterations: int) -> dict[str, Any]:
    """The table's ``meta``: the pattern's, and the raster's keys in the pattern's terms."""
    from scanctl.planning.planner import resolve_damped

    pl, rate = job.planner, job.control.rate_hz
    du = np.abs(np.diff(u, axis=0, prepend=0.0, append=0.0)).max(axis=0) * rate
    w_img = sp.w_des[sp.active]
    span = w_img.max(axis=0) - w_img.min(axis=0)
    exc = np.abs(sp.w_des - np.asarray(job.scan.center)[None]).max(axis=0)
    requested = job.scan.approach_s if job.scan.approach_s is not None else _default_entry(job, p)
    warnings = []
    if Te > requested:
        warnings.append(f"entry/exit lengthened from {requested * 1e3:.4g} ms to {Te * 1e3:.4g} ms to fit "
                        f"the amplifier (±{scanner.limit_v:g} V, {scanner.slew_v_per_s:.3g} V/s)")
    notes = [f"{rate / max(p.tones_hz):.3g} samples a period of the {max(p.tones_hz):g} Hz tone"]
    meta: dict[str, Any] = {
        "pattern": p.name,
        "tones_hz": list(p.tones_hz),
        "base_hz": p.base_hz,
        "imaging_s": p.imaging_s,
        "t0_s": sp.t0,
        # the raster's keys, in the pattern's terms: the design of the loop and the CLIs read them
        "transition_s": Te,
        "transition_s_requested": requested,
        "approach_s": Te,
        "limit_iterations": iterations,
        "line_s": 0.5 / p.base_hz,  # a "line" is half a base period: the loop design's f_fast = base_hz
        "lines": max(1, int(round(2 * p.imaging_s * p.base_hz))),
        "range_mode": "pattern",
        "active_range_m": dict(zip(AXES, map(float, span), strict=True)),
        "peak_excursion_m": dict(zip(AXES, map(float, exc), strict=True)),
        "turnaround_peak_m": 0.0,
        "mode": job.control.mode,
        "planner": {"modes": pl.modes, "sigma": pl.sigma, "step": pl.step,
                    "damped": resolve_damped(pl.damped, model), "residual": pl.residual,
                    "coupling": True, "inversion": f"stable 2x2 ZOH, {PASSES} passes",
                    "pattern": _signature(job, up)},
        "coupling": info,
        "axes": {ax: {"static_gain_full_m_per_v": float(g)} for ax, g in zip(AXES, gains, strict=True)},
        "u_peak_v": dict(zip(AXES, map(float, np.abs(u).max(axis=0)), strict=True)),
        "u_unc_peak_v": dict(zip(AXES, map(float, np.abs(u_unc).max(axis=0)), strict=True)),
        "slew_peak_v_per_s": dict(zip(AXES, map(float, du), strict=True)),
        "limits": {"limit_v": scanner.limit_v, "slew_v_per_s": scanner.slew_v_per_s},
        "scanner": scanner.name,
        "design_model": str(scanner.design_model_path),
        "job": job.to_dict(),
        "warnings": warnings,
        "notes": notes,
        "amp_gain": scanner.amp_gain,
    }
    return meta
