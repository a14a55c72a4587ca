"""Generic gains for a scanner at a rate, without a job (``scanctl tune`` without ``--job``), and the
frequency responses the other designs share (:func:`axis_response`, :func:`controller_response`).

Every job with ``gains: auto`` runs the design of :mod:`scanctl.feedback.auto` instead; this one
answers "which fixed PI + damping gains suit this scanner at this rate", from the design model
alone (no knowledge of the real plant).

The discrete loop per axis is ``L(z) = G(z) z^-1 K(z)``: ``G`` the design model's own-axis
response under ZOH (all its modes), ``z^-1`` the computational delay, ``K`` the PI plus the
damping filter of :mod:`scanctl.feedback.laws`; the error answers ``e = S r_err`` with
``S = 1 / (1 + L)``. A model error that shifts the eigenfrequencies (the paper's test model:
1–2 %) acts as a disturbance concentrated around the first resonance, and a static-gain error
as a slow one, so the design minimises ``mean log|S|`` over a band around the first mode and
over low frequencies, subject to a maximum sensitivity ``|S|_inf <= ms_max`` (modulus margin
``1/ms_max``) and a stable closed loop (:mod:`scanctl.feedback.stability`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize

from plant_sim.modal import ModalModel
from plant_sim.zoh import discretize
from scanctl.config.controller import PPF, ControllerSettings, Notch, Velocity
from scanctl.feedback.laws import controller_ss
from scanctl.feedback.stability import check_loop

__all__ = ["axis_response", "controller_response", "sensitivity", "params_from", "generic_grid",
           "GenericGains", "settings_from", "generic_gains", "design_grid", "Design", "design_gains"]


def axis_response(model: ModalModel, Ts: float, f_hz: np.ndarray, axis: int = 0) -> np.ndarray:
    """``G(e^{j w Ts})`` of the ZOH-sampled own-axis response (w[n] from u held over n-1..n),
    the residual compliance ``D`` included (it answers to the held sample: ``D z^-1``)."""
    d = discretize(model, Ts)
    z = np.exp(2j * np.pi * np.asarray(f_hz) * Ts)
    G = np.zeros(z.shape, complex)
    for k in range(d.n_modes):
        A, B = d.Ad[k], d.Bd[k]
        den = z * z - np.trace(A) * z + np.linalg.det(A)
        num = B[0] * z + (A[0, 1] * B[1] - A[1, 1] * B[0])
        G += d.c[axis, k] * d.b[k, axis] * num / den
    return G + d.d[axis, axis] / z


def controller_response(s: ControllerSettings, Ts: float, f_hz: np.ndarray) -> np.ndarray:
    """``K(e^{j w Ts})`` of :class:`scanctl.feedback.laws.AxisController`, without the delay."""
    z = np.exp(2j * np.pi * np.atleast_1d(np.asarray(f_hz, float)) * Ts)
    A, B, C, D = controller_ss(s, Ts)
    # C (zI - A)^-1 B + D for every z at once
    M = z[:, None, None] * np.eye(A.shape[0]) - A
    X = np.linalg.solve(M, np.broadcast_to(B[:, None], (z.size, B.size, 1)))[..., 0]
    return X @ C + D


def sensitivity(model: ModalModel, s: ControllerSettings, Ts: float, f_hz: np.ndarray,
                axis: int = 0) -> np.ndarray:
    z = np.exp(2j * np.pi * np.asarray(f_hz) * Ts)
    L = axis_response(model, Ts, f_hz, axis) * controller_response(s, Ts, f_hz) / z
    return 1.0 / (1.0 + L)


def params_from(s: ControllerSettings, G0: float, f1: float) -> np.ndarray:
    """The inverse of :func:`settings_from` (a start point for a search from existing gains)."""
    if s.damping == "velocity":
        v = s.velocity
        p = [s.kp * G0, s.ki * G0, v.gain * G0 * 2 * np.pi * f1 / 2, v.cutoff_hz / f1, v.zeta - 1e-3]
    elif s.damping == "ppf":
        p = [s.kp * G0, s.ki * G0, s.ppf.gain * G0, s.ppf.freq_hz / f1, s.ppf.zeta - 1e-3]
    else:
        p = [s.kp * G0, s.ki * G0, 0.0, 1.0, 1.0]
    n = s.notch
    return np.array(p + [n.freq_hz / f1, n.zeta_zero, n.zeta_pole - n.zeta_zero - 1e-3])


def generic_grid(model: ModalModel, Ts: float) -> np.ndarray:
    """Log grid to Nyquist plus dense points around every mode (their peaks are ~1 % wide)."""
    nyq = 0.5 / Ts
    f = [np.geomspace(2.0, 0.999 * nyq, 800)]
    for fk in model.f_hz[model.f_hz < nyq]:
        f.append(np.linspace(0.9 * fk, min(1.1 * fk, 0.999 * nyq), 161))
    return np.unique(np.concatenate(f))


@dataclass
class GenericGains:
    """The generic design's gains and its |S| figures on the design model."""

    settings: ControllerSettings
    s_max: float  # max |S| over the grid
    s_band: float  # geometric mean |S| over the resonance band
    s_low: float  # geometric mean |S| over the low band
    spectral_radius: float


def settings_from(p: np.ndarray, damping: str, G0: float, f1: float, nyq: float = 25e3) -> ControllerSettings:
    """Dimensionless parameters to gains: (kp G0, ki G0 [rad/s], damping gain, f/f1, zeta) and,
    for a notched design, (notch centre / f1, notch zeta_zero, zeta_pole - zeta_zero); the
    centre is kept below 0.98 of Nyquist."""
    kpn, kin, gn, fr, zf = (float(v) for v in p[:5])
    kp, ki = max(kpn, 0.0) / G0, max(kin, 0.0) / G0
    notch = Notch()
    if len(p) > 5:
        fn, zz, dz = (float(v) for v in p[5:8])
        zz = abs(zz)
        notch = Notch(freq_hz=min(abs(fn) * f1, 0.98 * nyq), zeta_zero=zz, zeta_pole=zz + abs(dz) + 1e-3)
    if damping == "velocity":
        # added damping of the first mode ~ gain G0 w1 / 2: gn is that added damping ratio
        vel = Velocity(gain=max(gn, 0.0) * 2 / (G0 * 2 * np.pi * f1), cutoff_hz=abs(fr) * f1,
                       zeta=abs(zf) + 1e-3)
        return ControllerSettings(kp=kp, ki=ki, damping="velocity", velocity=vel, notch=notch)
    if damping == "ppf":
        return ControllerSettings(kp=kp, ki=ki, damping="ppf", notch=notch,
                                  ppf=PPF(gain=max(gn, 0.0) / G0, freq_hz=abs(fr) * f1, zeta=abs(zf) + 1e-3))
    return ControllerSettings(kp=kp, ki=ki, damping="none")


def generic_gains(model: ModalModel, Ts: float, damping: str = "velocity", ms_max: float = 2.0,
                 band: tuple[float, float] = (0.8, 1.25), low_hz: tuple[float, float] = (2.0, 100.0),
                 no_gain_below: float = 1.6, no_gain_max: float = 1.1,
                 starts: list[list[float]] | None = None) -> GenericGains:
    """Minimise ``mean log|S|`` over the resonance band and the low band, subject to
    ``|S|_inf <= ms_max`` and ``|S| <= no_gain_max`` below ``no_gain_below * f1`` (where a raster's
    energy is, so the loop may not amplify errors there; it pays the Bode integral above)."""
    x = model.modes_of("x")
    if x.size == 0:
        raise ValueError("the design model has no x-excited mode to design for")
    f1 = float(model.f_hz[x[0]])
    G0 = float(model.static_gain()[0, 0])
    f = generic_grid(model, Ts)
    in_band = (f >= band[0] * f1) & (f <= band[1] * f1)
    in_low = (f >= low_hz[0]) & (f <= low_hz[1])
    below = f <= no_gain_below * f1

    def evaluate(p):
        s = settings_from(p, damping, G0, f1, 0.5 / Ts)
        a = np.abs(sensitivity(model, s, Ts, f))
        return s, a

    def cost(p):
        s, a = evaluate(p)
        chk = check_loop(model, s, Ts)
        if not chk.stable:
            return 1e3
        return (np.log(a[in_band]).mean() + np.log(a[in_low]).mean()
                + 20.0 * max(0.0, a.max() - ms_max) + 20.0 * max(0.0, a[below].max() - no_gain_max))

    if starts is None:
        starts = {"velocity": [[0.0, 50.0, 0.2, 2.0, 0.5], [0.02, 300.0, 0.3, 1.8, 0.2],
                               [0.0, 100.0, 0.1, 3.0, 0.7]],
                  "ppf": [[0.0, 50.0, 0.5, 1.3, 0.5], [0.0, 300.0, 0.3, 1.0, 0.3]],
                  "none": [[0.01, 20.0, 0.0, 1.0, 1.0]]}[damping]
    # a gentle loop, stable at any sensible rate: tried only when no start above is feasible
    fallback = {"velocity": [0.0, 5.0, 0.01, 2.0, 0.7], "ppf": [0.0, 5.0, 0.05, 1.2, 0.5],
                "none": [0.0, 5.0, 0.0, 1.0, 1.0]}[damping]
    best = None
    for x0 in [*starts, fallback]:
        if x0 is fallback and best is not None and best.fun < 1e3:
            break
        r = minimize(cost, x0, method="Nelder-Mead", options={"maxfev": 800, "xatol": 1e-4, "fatol": 1e-5})
        if best is None or r.fun < best.fun:
            best = r
    s, a = evaluate(best.x)
    chk = check_loop(model, s, Ts)
    if not chk.stable:
        from plant_sim.schema import ConfigError

        raise ConfigError("rate", f"no stable {damping} design found at {1 / Ts:g} Hz from the "
                          f"starting points tried; try --damping none or another rate")
    return GenericGains(s, float(a.max()), float(np.exp(np.log(a[in_band]).mean())),
                  float(np.exp(np.log(a[in_low]).mean())), chk.spectral_radius)


# the names of before (scripts and tests use them)
design_grid = generic_grid
Design = GenericGains
design_gains = generic_gains
