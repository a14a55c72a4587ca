"""Feedback controllers of the 2DOF scheme (paper Fig. 3), discrete, per axis.

The outer loop is the paper's SISO PI on the tracking error ``e = w_ref - w``. Because a PI
alone on a 0.5 %-damped 850 Hz mode is stable only for tiny gains (≈ 10 Hz bandwidth), an inner
**positive position feedback** (PPF) loop damps the first bending mode first:

``C_ppf(s) = Gamma * omega_f^2 / (s^2 + 2 zeta_f omega_f s + omega_f^2)``, fed back positively
on the displacement (Fanson & Caughey, AIAA J. 28:717, 1990; on a piezo tube scanner with its
displacement sensor: Mahmood & Moheimani, Rev. Sci. Instrum. 80:063705, 2009). It acts on the
tracking error rather than on ``w`` itself, so a perfectly tracked feedforward leaves it
silent: ``u_fb = PI(e) - C_ppf(e)``. The controller output computed from the sample at tick n is
applied at tick n + 1 (one-sample computational delay).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from plant_sim.schema import ConfigError, check_keys, choice, mapping, number


@dataclass(frozen=True)
class PPF:
    gain: float = 0.0  # Gamma, V/m; the loop gain Gamma * G0 must stay below 1
    freq_hz: float = 850.0
    zeta: float = 0.3


@dataclass(frozen=True)
class Velocity:
    gain: float = 0.0  # V s/m on the filtered error rate
    cutoff_hz: float = 3000.0  # 2nd-order roll-off of the differentiator
    zeta: float = 0.7071  # damping of the roll-off (1/sqrt(2): Butterworth)


@dataclass(frozen=True)
class ControllerSettings:
    kp: float = 0.0  # V/m
    ki: float = 0.0  # V/(m s)
    damping: str = "ppf"  # ppf | velocity | none
    ppf: PPF = PPF()
    velocity: Velocity = Velocity()
    antiwindup: bool = True

    def damping_filter(self) -> tuple[float, float, float, float]:
        """``(freq_hz, zeta, c_q, c_qd)``: the damping loop's 2nd-order filter on ``e``,
        ``q'' + 2 zeta w q' + w^2 q = e``, and its output ``c_q q + c_qd q'`` added to u_fb."""
        if self.damping == "ppf" and self.ppf.gain > 0:
            w = 2 * np.pi * self.ppf.freq_hz
            return self.ppf.freq_hz, self.ppf.zeta, -self.ppf.gain * w * w, 0.0
        if self.damping == "velocity" and self.velocity.gain > 0:
            w = 2 * np.pi * self.velocity.cutoff_hz
            return self.velocity.cutoff_hz, self.velocity.zeta, 0.0, self.velocity.gain * w * w
        return 1000.0, 1.0, 0.0, 0.0


def _block(raw, field: str, cls, bounds: dict[str, tuple[float, float | None, bool]]):
    """A damping block (``ppf``, ``velocity``): each key a number in (lo, hi), defaults from cls."""
    if raw is None:
        return cls()
    raw = mapping(raw, field)
    check_keys(raw, field, set(), set(bounds))
    d = cls()
    return cls(**{k: number(raw.get(k, getattr(d, k)), f"{field}.{k}", lo=lo, hi=hi, lo_open=lo_open)
                  for k, (lo, hi, lo_open) in bounds.items()})


def parse_controller(raw, field: str = "controller") -> ControllerSettings:
    if raw is None:
        return ControllerSettings()
    raw = mapping(raw, field)
    check_keys(raw, field, set(), {"kp", "ki", "damping", "ppf", "velocity", "antiwindup"})
    ppf = _block(raw.get("ppf"), f"{field}.ppf", PPF,
                 {"gain": (0.0, None, False), "freq_hz": (0.0, None, True), "zeta": (0.0, 2.0, True)})
    vel = _block(raw.get("velocity"), f"{field}.velocity", Velocity,
                 {"gain": (0.0, None, False), "cutoff_hz": (0.0, None, True), "zeta": (0.0, 2.0, True)})
    aw = raw.get("antiwindup", True)
    if not isinstance(aw, bool):
        raise ConfigError(f"{field}.antiwindup", f"must be true or false, got {aw!r}")
    return ControllerSettings(
        kp=number(raw.get("kp", 0.0), f"{field}.kp", lo=0.0),
        ki=number(raw.get("ki", 0.0), f"{field}.ki", lo=0.0),
        damping=choice(raw.get("damping", "ppf"), f"{field}.damping", ("ppf", "velocity", "none")),
        ppf=ppf,
        velocity=vel,
        antiwindup=aw,
    )


def filter_discrete(freq_hz: float, zeta: float, Ts: float) -> tuple[np.ndarray, np.ndarray]:
    """ZOH discretisation of ``q'' + 2 zeta w q' + w^2 q = e``: ``(q, q')+ = Af (q, q') + bf e``."""
    w = 2 * np.pi * freq_hz
    F = np.zeros((3, 3))
    F[0, 1] = 1.0
    F[1, 0], F[1, 1], F[1, 2] = -w * w, -2 * zeta * w, 1.0
    E = expm(F * Ts)
    return E[:2, :2], E[:2, 2]


class AxisController:
    """PI + PPF on one axis, with anti-windup and the one-sample delay. Scalar, allocation-free.

    ``update(e, saturated)`` returns the feedback voltage to apply *now* (computed last tick)
    and computes the next one from ``e``.
    """

    def __init__(self, s: ControllerSettings, Ts: float):
        self.kp, self.ki_ts = s.kp, s.ki * Ts
        self.antiwindup = s.antiwindup
        f, z, self.c_q, self.c_qd = s.damping_filter()
        Af, bf = filter_discrete(f, z, Ts)
        self.a11, self.a12, self.a21, self.a22 = (float(v) for v in Af.ravel())
        self.b1, self.b2 = float(bf[0]), float(bf[1])
        self.reset()

    def reset(self) -> None:
        self.integ = 0.0
        self.q = 0.0
        self.qd = 0.0
        self.pending = 0.0

    def update(self, e: float, saturated_sign: float) -> float:
        out = self.pending
        # anti-windup: do not integrate further into the saturation the last output hit
        if not (self.antiwindup and saturated_sign * e > 0):
            self.integ += self.ki_ts * e
        q, qd = self.q, self.qd
        self.pending = self.kp * e + self.integ + self.c_q * q + self.c_qd * qd
        self.q = self.a11 * q + self.a12 * qd + self.b1 * e
        self.qd = self.a21 * q + self.a22 * qd + self.b2 * e
        return out
