"""The scanner config's ``controller`` section: the feedback laws' settings, declared once.

``controller: auto`` is short for ``{gains: auto}``. What each block means (PI, positive position
feedback, band-limited velocity feedback, the notch on the damping path, the parallel second-order
terms) and how it is discretised: :mod:`scanctl.feedback.laws`, which runs them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from plant_sim.schema import (
    ConfigError,
    flag,
    one_of,
    optional,
    parse_section,
    real,
    section,
    section_schema,
    setting,
    typed,
    whole,
)

__all__ = ["PPF", "Velocity", "Notch", "Term", "AutoSettings", "ControllerSettings", "FIXED_KEYS",
           "parse_controller"]


_GAIN = real(lo=0.0)
_FREQ = real(lo=0.0, lo_open=True)
_ZETA = real(0.0, 2.0, lo_open=True)


@dataclass(frozen=True)
class PPF:
    """``controller.ppf``: positive position feedback on the error."""

    gain: float = setting(0.0, _GAIN, "Gamma, V/m; the loop gain Gamma * G0 must stay below 1")
    freq_hz: float = setting(850.0, _FREQ, "filter frequency, Hz")
    zeta: float = setting(0.3, _ZETA, "filter damping")


@dataclass(frozen=True)
class Velocity:
    """``controller.velocity``: band-limited velocity feedback on the error."""

    gain: float = setting(0.0, _GAIN, "V s/m on the filtered error rate")
    cutoff_hz: float = setting(3000.0, _FREQ, "2nd-order roll-off of the differentiator, Hz")
    zeta: float = setting(0.7071, _ZETA, "damping of the roll-off (1/sqrt(2): Butterworth)")


@dataclass(frozen=True)
class Notch:
    """``controller.notch``: a band-stop on the damping path."""

    freq_hz: float = setting(0.0, real(lo=0.0), "centre of the stop band, Hz; 0: no notch")
    zeta_zero: float = setting(0.0, real(0.0, 2.0), "depth: 0 is a full null at freq_hz")
    zeta_pole: float = setting(0.7, real(0.0, 4.0, lo_open=True), "width: larger is wider")

    def check(self, field: str) -> None:
        if self.freq_hz > 0 and self.zeta_pole <= self.zeta_zero:
            raise ConfigError(f"{field}.zeta_pole",
                              f"must exceed zeta_zero ({self.zeta_zero:g}) for a stop band, "
                              f"got {self.zeta_pole:g}")


@dataclass(frozen=True)
class Term:
    """``controller.terms[i]``: a parallel second-order term (a mode of the controller)."""

    freq_hz: float = setting(parse=_FREQ, doc="pole frequency, Hz")
    gain: float = setting(parse=_GAIN, doc="|c|, the residue's modulus, V/(m s)")
    zeta: float = setting(0.0, real(0.0, 1.0, hi_open=True), "pole damping; 0: a resonator")
    phase_deg: float = setting(0.0, real(-180.0, 180.0), "the residue's phase, degrees")

    @property
    def residue(self) -> complex:
        """``c`` in V/(m s)."""
        return self.gain * np.exp(1j * np.deg2rad(self.phase_deg))


def _terms(value: Any, field: str) -> tuple[Term, ...]:
    if not isinstance(value, list | tuple):
        raise ConfigError(field, f"must be a list of terms, got {type(value).__name__}")
    return tuple(parse_section(Term, v, f"{field}[{i}]") for i, v in enumerate(value))


typed(_terms, {"type": "array", "items": section_schema(Term)})


@dataclass(frozen=True)
class AutoSettings:
    """``controller.auto``: what a ``gains: auto`` design must guarantee, and its structure."""

    ms_max: float = setting(2.5, real(1.2, 10.0), "|S| bound on every mode frequency ±uncertainty")
    uncertainty: float | None = setting(None, optional(real(0.0, 0.2, lo_open=True)),
                                        "relative mode-frequency error the |S| bound holds for; null: the "
                                        "design model's (an FE model: 0.12; scanctl/feedback/uncertainty.py)")
    gain_uncertainty: float | None = setting(None, optional(real(0.0, 0.2)),
                                             "relative static-gain error designed for; null: the design "
                                             "model's (an FE model: 0.15)")
    stability_range: float = setting(0.05, real(0.0, 0.5, lo_open=True),
                                     "stay stable for mode-frequency errors up to this")
    harmonics: int = setting(8, whole(0, 16), "resonators at the fast axis' harmonics, at most")
    k_max: float = setting(5.0, real(0.1, 1000.0), "|K| G0 above 1.5 f1, at most (noise gain)")

    def check(self, field: str) -> None:
        if self.uncertainty is not None and self.stability_range < self.uncertainty:
            raise ConfigError(f"{field}.stability_range",
                              f"must be at least uncertainty ({self.uncertainty:g}), "
                              f"got {self.stability_range:g}")


@dataclass(frozen=True)
class ControllerSettings:
    """The scanner config's ``controller`` section: PI + damping loop (+ notch, + terms) per axis,
    or ``gains: auto`` (designed for each job from the design model, :mod:`scanctl.feedback.design`)."""

    gains: str = setting("fixed", one_of("fixed", "auto"),
                         "fixed: the gains below; auto: designed for each job")
    auto: AutoSettings = setting(AutoSettings(), section(AutoSettings), "what an auto design guarantees")
    kp: float = setting(0.0, _GAIN, "proportional gain, V/m")
    ki: float = setting(0.0, _GAIN, "integral gain, V/(m s)")
    damping: str = setting("velocity", one_of("ppf", "velocity", "none"), "the damping loop")
    ppf: PPF = setting(PPF(), section(PPF), "positive position feedback block")
    velocity: Velocity = setting(Velocity(), section(Velocity), "velocity feedback block")
    notch: Notch = setting(Notch(), section(Notch), "band-stop on the damping path")
    terms: tuple[Term, ...] = setting((), _terms, "parallel second-order terms (resonators, shaping)")
    antiwindup: bool = setting(True, flag, "stop integrating into a saturation")

    @property
    def is_auto(self) -> bool:
        return self.gains == "auto"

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


# the keys of fixed gains: meaningless (and refused) with ``gains: auto``
FIXED_KEYS = ("kp", "ki", "damping", "ppf", "velocity", "notch", "terms")


def parse_controller(raw: Any, field: str = "controller") -> ControllerSettings:
    """Controller settings from a scanner config's ``controller`` section.

    Parameters
    ----------
    raw : the section: a mapping, ``None`` (defaults: fixed, all gains 0) or the string ``auto``
        (short for ``{gains: auto}``).
    field : its dotted name, for errors.
    """
    if raw == "auto":
        raw = {"gains": "auto"}
    s = parse_section(ControllerSettings, raw, field)
    given = set(raw or {})
    if s.is_auto:
        for key in FIXED_KEYS:
            if key in given:
                raise ConfigError(f"{field}.{key}", "a fixed gain, but gains: auto designs the controller "
                                  "for each job; drop it, or say gains: fixed")
    elif "auto" in given:
        raise ConfigError(f"{field}.auto", "only with gains: auto")
    return s
