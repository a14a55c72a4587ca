"""A raster scan job: YAML file or JSON message, the same fields, validated once.

A job knows nothing of the instrument (limits, gains and models are in the scanner config)::

    scan:
      range: [20.0e-6, 20.0e-6]    # full range x (slow, staircase) and y (fast, triangle), m
      center: [0.0, 0.0]           # m (optional)
      lines: 16                    # number of x positions, >= 2
      fast_axis_hz: 250            # triangle frequency of y: one line every 1/(2 f) s
      transition_s: 0.5e-3         # each x step / y velocity reversal, < one line
      approach_s: 5.0e-3           # optional: move from rest to the start corner and back
    control:
      mode: 2dof                   # uncompensated | feedforward | feedback | 2dof
      rate_hz: 50000
    planner:                       # optional
      modes: 3                     # subsystem order m (eq. 11)
      sigma: 1.0                   # Gevrey exponent of eq. (14)
      step: gevrey                 # gevrey | polynomial
      damped: auto                 # auto | true | false: plan with the model's modal damping
      residual: true               # quasi-static correction for the truncated modes
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from plant_sim.schema import (
    ConfigError,
    check_keys,
    choice,
    integer,
    mapping,
    number,
    positive,
    read_yaml,
    vector,
)

__all__ = ["MODES", "STEPS", "MAX_SAMPLES", "Scan", "Control", "Planner", "Job", "parse_job",
           "load_job"]

MODES = ("uncompensated", "feedforward", "feedback", "2dof")
STEPS = ("gevrey", "polynomial")
# A table longer than this is almost certainly a unit mistake (and would need > 2 GB).
MAX_SAMPLES = 50_000_000


@dataclass(frozen=True)
class Scan:
    range: tuple[float, float]
    lines: int
    fast_axis_hz: float
    transition_s: float
    center: tuple[float, float] = (0.0, 0.0)
    approach_s: float | None = None

    @property
    def line_s(self) -> float:
        """Duration of one line, ``1/(2 f)``."""
        return 0.5 / self.fast_axis_hz


@dataclass(frozen=True)
class Control:
    mode: str
    rate_hz: float


@dataclass(frozen=True)
class Planner:
    modes: int = 3
    sigma: float = 1.0
    step: str = "gevrey"
    damped: bool | str = "auto"
    residual: bool = True


@dataclass(frozen=True)
class Job:
    scan: Scan
    control: Control
    planner: Planner = field(default_factory=Planner)

    def to_dict(self) -> dict[str, Any]:
        """All fields, defaults filled in: parsing this gives the same job back.

        Each section is a flat frozen dataclass of numbers, strings and tuples, so shallow copies
        suffice (a third of ``dataclasses.asdict``'s cost; the daemon calls this before an ack)."""
        d = {f.name: dict(vars(getattr(self, f.name))) for f in fields(self)}
        scan = d["scan"]
        scan["range"], scan["center"] = list(self.scan.range), list(self.scan.center)
        if scan["approach_s"] is None:
            del scan["approach_s"]
        return d

    def hash(self) -> str:
        """First 16 hex digits of the sha256 of the canonical JSON of :meth:`to_dict`."""
        blob = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _boolean(value: Any, field_: str) -> bool:
    if not isinstance(value, bool):
        raise ConfigError(field_, f"must be true or false, got {type(value).__name__} {value!r}")
    return value


def _scan(raw: Any) -> Scan:
    f = "scan"
    raw = mapping(raw, f)
    check_keys(raw, f, {"range", "lines", "fast_axis_hz", "transition_s"}, {"center", "approach_s"})
    rng = vector(raw["range"], "scan.range", 2)
    for i, r in enumerate(rng):
        if not r > 0:
            raise ConfigError(f"scan.range[{i}]", f"must be > 0, got {r:g}")
    center = vector(raw.get("center", [0.0, 0.0]), "scan.center", 2)
    lines = integer(raw["lines"], "scan.lines", lo=2)
    f_hz = positive(raw["fast_axis_hz"], "scan.fast_axis_hz")
    trans = positive(raw["transition_s"], "scan.transition_s")
    line_s = 0.5 / f_hz
    if trans >= line_s:
        raise ConfigError("scan.transition_s", f"{trans:g} s is not shorter than a line "
                          f"(1/(2·fast_axis_hz) = {line_s:g} s): no constant-velocity section left")
    approach = raw.get("approach_s")
    if approach is not None:
        approach = positive(approach, "scan.approach_s")
    return Scan(rng, lines, f_hz, trans, center, approach)


def _control(raw: Any) -> Control:
    f = "control"
    raw = mapping(raw, f)
    check_keys(raw, f, {"mode", "rate_hz"}, set())
    return Control(choice(raw["mode"], "control.mode", MODES), positive(raw["rate_hz"], "control.rate_hz"))


def _planner(raw: Any) -> Planner:
    if raw is None:
        return Planner()
    f = "planner"
    raw = mapping(raw, f)
    check_keys(raw, f, set(), {"modes", "sigma", "step", "damped", "residual"})
    d = Planner()
    damped = raw.get("damped", d.damped)
    if not (isinstance(damped, bool) or damped == "auto"):
        raise ConfigError("planner.damped", f"must be true, false or auto, got {damped!r}")
    return Planner(
        modes=integer(raw.get("modes", d.modes), "planner.modes", lo=1, hi=20),
        sigma=number(raw.get("sigma", d.sigma), "planner.sigma", lo=0.0, hi=10.0, lo_open=True),
        step=choice(raw.get("step", d.step), "planner.step", STEPS),
        damped=damped,
        residual=_boolean(raw.get("residual", d.residual), "planner.residual"),
    )


def parse_job(raw: Any) -> Job:
    """Validate a raw mapping (from YAML or a JSON message) into a :class:`Job`.

    Raises
    ------
    ConfigError
        Naming the dotted field and the reason, for unknown or missing keys, wrong types,
        zero or negative rates, ``lines < 2``, a transition not shorter than a line, an
        unknown control mode, or a job whose table would exceed ``MAX_SAMPLES``.
    """
    raw = mapping(raw, "job")
    check_keys(raw, "", {"scan", "control"}, {"planner"})
    scan = _scan(raw["scan"])
    control = _control(raw["control"])
    planner = _planner(raw.get("planner"))
    samples_per_line = scan.line_s * control.rate_hz
    if samples_per_line < 4:
        raise ConfigError("control.rate_hz", f"{control.rate_hz:g} Hz gives {samples_per_line:.2g} "
                          f"samples per line of {scan.line_s:g} s: at least 4 are needed")
    if scan.lines * samples_per_line > MAX_SAMPLES:
        raise ConfigError("scan.lines", f"{scan.lines} lines at {control.rate_hz:g} Hz need "
                          f"{scan.lines * samples_per_line:.3g} samples (limit {MAX_SAMPLES:.0e})")
    return Job(scan, control, planner)


def load_job(path: str | Path) -> Job:
    """Read and validate a job file (YAML; JSON is valid YAML)."""
    return parse_job(read_yaml(path, "job file"))
