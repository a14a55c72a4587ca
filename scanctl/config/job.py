"""A raster scan job: YAML file or JSON message, the same fields, validated once.

A job knows nothing of the instrument (limits, gains and models are in the scanner config)::

    scan:
      range: [20.0e-6, 20.0e-6]    # full range x (slow, staircase) and y (fast, triangle), m
      center: [0.0, 0.0]           # m (optional)
      lines: 16                    # number of x positions, >= 2
      fast_axis_hz: 250            # triangle frequency of y: one line every 1/(2 f) s
      transition_s: 0.5e-3         # each x step / y velocity reversal, < one line
      approach_s: 5.0e-3           # optional: move from rest to the start corner and back
      range_mode: image            # image (default): range is the imaged, constant-velocity
                                   # region, the y turnarounds lie outside it; path: range is
                                   # the sharp triangle's (the paper's), the image is smaller
    control:
      mode: 2dof                   # uncompensated | feedforward | feedback | 2dof
      rate_hz: 50000
    planner:                       # optional
      modes: 3                     # subsystem order m (eq. 11)
      sigma: 1.0                   # Gevrey exponent of eq. (14)
      step: gevrey                 # gevrey | polynomial
      damped: auto                 # auto | true | false: plan with the model's modal damping
      residual: true               # quasi-static correction for the truncated modes
      coupling: false              # true: also cancel the design model's x<->y coupling
    learning:                      # optional: iterative learning control across frames
      mode: ilc                    # none (default) | ilc
      model: design                # design (the scanner's design model) | a model .npz file
      gain: 0.5                    # learning gain: half the error per frame, noise averaged
      q_cutoff_hz: 12000           # zero-phase Butterworth Q: cutoff (default 0.24 rate_hz), order
      q_order: 8
      uncertainty: 0.04            # Q keeps |Q (1 - L G)| < 1 for every mode frequency +-4 %
      growth_tolerance: 0.05       # a frame is worse only beyond this fraction of the last
      worse_factor: 1.5            # a frame this much worse than the last on either axis stops learning
      reset: false                 # true: start over, not from the stored learned table

``scan.frames: K`` (default 1) plays the scan K times; with ``learning.mode: ilc`` the tables
are learned between frames (:mod:`scanctl.learning`).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from plant_sim.schema import (
    ConfigError,
    check_keys,
    flag,
    mapping,
    one_of,
    optional,
    parse_section,
    read_yaml,
    real,
    section_schema,
    setting,
    typed,
    vector,
    whole,
)

__all__ = ["MODES", "RANGE_MODES", "MAX_RANGE_M", "STEPS", "MAX_SAMPLES", "MAX_FRAMES", "LEARNING_MODES",
           "Scan", "Control", "Planner", "Learning", "Job", "parse_job", "load_job", "job_schema"]

MODES = ("uncompensated", "feedforward", "feedback", "2dof")
RANGE_MODES = ("image", "path")
STEPS = ("gevrey", "polynomial")
LEARNING_MODES = ("none", "ilc")
MAX_FRAMES = 10_000
# A table longer than this is almost certainly a unit mistake (and would need > 2 GB).
MAX_SAMPLES = 50_000_000


# A tube scanner's lateral range is at most ~0.2 mm; a flexure stage's a few mm: a scan beyond
# this is a unit mistake (µm typed where m are meant, or mm for m).
MAX_RANGE_M = 0.01


def _pair(positive_only: bool):
    def parse(value: Any, field_: str) -> tuple[float, float]:
        v = vector(value, field_, 2)
        for i, r in enumerate(v):
            if positive_only and not r > 0:
                raise ConfigError(f"{field_}[{i}]", f"must be > 0, got {r:g}")
            if abs(r) > MAX_RANGE_M:
                raise ConfigError(f"{field_}[{i}]", f"{r:g} m is beyond any scanner ({MAX_RANGE_M:g} m): "
                                  f"configs are in SI units (20 µm is 20.0e-6)")
        return v
    item = {"type": "number", "minimum": -MAX_RANGE_M, "maximum": MAX_RANGE_M}
    if positive_only:
        item = {"type": "number", "exclusiveMinimum": 0.0, "maximum": MAX_RANGE_M}
    return typed(parse, {"type": "array", "items": item, "minItems": 2, "maxItems": 2})


def _damped(value: Any, field_: str) -> bool | str:
    if not (isinstance(value, bool) or value == "auto"):
        raise ConfigError(field_, f"must be true, false or auto, got {value!r}")
    return value


typed(_damped, {"anyOf": [{"type": "boolean"}, {"const": "auto"}]})


_POSITIVE = real(lo=0.0, lo_open=True)


@dataclass(frozen=True)
class Scan:
    """The job's ``scan`` section: the raster (SI units)."""

    range: tuple[float, float] = setting(parse=_pair(True), doc="full range x (slow) and y (fast), m")
    lines: int = setting(parse=whole(lo=2), doc="number of x positions")
    fast_axis_hz: float = setting(parse=_POSITIVE, doc="triangle frequency of y, Hz")
    transition_s: float = setting(parse=_POSITIVE, doc="each x step / y velocity reversal, s")
    center: tuple[float, float] = setting((0.0, 0.0), _pair(False), "centre of the raster, m")
    approach_s: float | None = setting(None, optional(_POSITIVE), "move from rest to the start and back, s")
    range_mode: str = setting("image", one_of(*RANGE_MODES),
                              "image: range is the imaged region; path: the sharp triangle's")
    frames: int = setting(1, whole(1, MAX_FRAMES), "how many times the scan is played (learning between)")

    @property
    def line_s(self) -> float:
        """Duration of one line, ``1/(2 f)``."""
        return 0.5 / self.fast_axis_hz

    def path_range(self, transition_s: float) -> tuple[float, float]:
        """The full range (x, y) of the sharp raster the transitions round off (m).

        With ``range_mode: image`` the constant-velocity part of each line, ``T_l - T`` long,
        spans the asked y range, so the triangle's velocity is ``R_y / (T_l - T)`` and its sharp
        range ``R_y T_l / (T_l - T)``; the x lines are the image's rows either way.
        """
        rx, ry = self.range
        if self.range_mode == "image":
            ry = ry * self.line_s / (self.line_s - transition_s)
        return rx, ry

    def check(self, field_: str) -> None:
        if self.transition_s >= self.line_s:
            raise ConfigError(f"{field_}.transition_s",
                              f"{self.transition_s:g} s is not shorter than a line (1/(2·fast_axis_hz) = "
                              f"{self.line_s:g} s): no constant-velocity section left")


@dataclass(frozen=True)
class Control:
    """The job's ``control`` section: which of the paper's four cases, at which rate."""

    mode: str = setting(parse=one_of(*MODES), doc="uncompensated | feedforward | feedback | 2dof")
    rate_hz: float = setting(parse=_POSITIVE, doc="control rate, Hz")


@dataclass(frozen=True)
class Planner:
    """The job's optional ``planner`` section."""

    modes: int = setting(3, whole(1, 20), "subsystem order m per axis (eq. 11)")
    sigma: float = setting(1.0, real(0.0, 10.0, lo_open=True), "Gevrey exponent of eq. (14)")
    step: str = setting("gevrey", one_of(*STEPS), "gevrey | polynomial")
    damped: bool | str = setting("auto", _damped, "auto | true | false: plan with the modal damping")
    residual: bool = setting(True, flag, "quasi-static correction for the truncated modes")
    coupling: bool = setting(False, flag, "also cancel the design model's x-y coupling (2x2 inversion)")


def _learning_model(value: Any, field_: str) -> str:
    if not isinstance(value, str) or not value:
        raise ConfigError(field_, f"must be 'design' or the path of a model .npz file, got {value!r}")
    if value != "design" and not value.endswith(".npz"):
        raise ConfigError(field_, f"must be 'design' or a model .npz file (e.g. from scanctl identify), "
                          f"got {value!r}")
    return value


typed(_learning_model, {"type": "string", "pattern": r"^(design|.+\.npz)$"})


@dataclass(frozen=True)
class Learning:
    """The job's optional ``learning`` section: iterative learning control across frames."""

    mode: str = setting("none", one_of(*LEARNING_MODES), "none | ilc: learn the tables between frames")
    model: str = setting("design", _learning_model,
                         "learning model: design (the scanner's design model) or a model .npz file "
                         "(relative to the job file)")
    gain: float = setting(0.5, real(0.0, 2.0, lo_open=True, hi_open=True),
                          "learning gain of the model-inverse law (1: the whole error at once)")
    q_cutoff_hz: float | None = setting(None, optional(_POSITIVE),
                                        "cutoff of the zero-phase Butterworth Q filter, Hz "
                                        "(default: 0.24 control.rate_hz, 12 kHz at 50 kHz)")
    q_order: int = setting(8, whole(1, 20), "order of the Butterworth Q filter")
    uncertainty: float = setting(0.04, real(0.0, 0.2),
                                 "relative mode-frequency error of the learning model that Q tolerates")
    growth_tolerance: float = setting(0.05, real(0.0, 1.0),
                                      "a frame counts as worse only beyond this fraction of the one before")
    worse_factor: float = setting(1.5, real(1.0, 100.0, lo_open=True),
                                  "a frame worse than the one before by more than this factor on either "
                                  "axis stops learning at once (never learned from)")
    reset: bool = setting(False, flag, "true: start from the planned table, not from a stored learned one")

    def cutoff_hz(self, rate_hz: float) -> float:
        """Q's cutoff at control rate ``rate_hz``: ``q_cutoff_hz``, else ``0.24 rate_hz``."""
        return self.q_cutoff_hz if self.q_cutoff_hz is not None else 0.24 * rate_hz


@dataclass(frozen=True)
class Job:
    scan: Scan
    control: Control
    planner: Planner = field(default_factory=Planner)
    learning: Learning = field(default_factory=Learning)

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
        """First 16 hex digits of the sha256 of the canonical JSON of :meth:`to_dict`.

        ``learning.reset`` is left out: a job that starts over is the same job, and the learned
        table it leaves is the next identical job's start (:mod:`scanctl.learning.store`).
        ``scan.frames: 1``, a default ``learning`` section and a default ``learning.worse_factor``
        are left out too, so a job that does not use them keeps the hash it had before they existed."""
        d = self.to_dict()
        if d["scan"]["frames"] == 1:
            del d["scan"]["frames"]
        # reset left out, and a default worse_factor (added later: the jobs before it keep their hash)
        later = {"worse_factor": Learning().worse_factor}
        d["learning"] = {k: v for k, v in d["learning"].items()
                         if k != "reset" and (k not in later or later[k] != v)}
        if d["learning"] == {k: v for k, v in vars(Learning()).items() if k != "reset" and k not in later}:
            del d["learning"]
        blob = json.dumps(d, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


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
    check_keys(raw, "", {"scan", "control"}, {"planner", "learning"})
    scan = parse_section(Scan, raw["scan"], "scan")
    control = parse_section(Control, raw["control"], "control")
    planner = parse_section(Planner, raw.get("planner"), "planner")
    learning = parse_section(Learning, raw.get("learning"), "learning")
    if learning.q_cutoff_hz is not None and learning.q_cutoff_hz >= control.rate_hz / 2:
        raise ConfigError("learning.q_cutoff_hz", f"{learning.q_cutoff_hz:g} Hz is not below the Nyquist "
                          f"frequency of control.rate_hz ({control.rate_hz / 2:g} Hz)")
    samples_per_line = scan.line_s * control.rate_hz
    if samples_per_line < 4:
        raise ConfigError("control.rate_hz", f"{control.rate_hz:g} Hz gives {samples_per_line:.2g} "
                          f"samples per line of {scan.line_s:g} s: at least 4 are needed")
    if scan.lines * samples_per_line > MAX_SAMPLES:
        raise ConfigError("scan.lines", f"{scan.lines} lines at {control.rate_hz:g} Hz need "
                          f"{scan.lines * samples_per_line:.3g} samples (limit {MAX_SAMPLES:.0e})")
    return Job(scan, control, planner, learning)


def load_job(path: str | Path) -> Job:
    """Read and validate a job file (YAML; JSON is valid YAML). A relative ``learning.model``
    path is taken relative to the job file's folder, as the scanner's model paths are to theirs."""
    job = parse_job(read_yaml(path, "job file"))
    m = job.learning.model
    if m != "design" and not Path(m).is_absolute():
        job = replace(job, learning=replace(job.learning, model=str(Path(path).resolve().parent / m)))
    return job


def job_schema() -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) of a job file or message, from the same declarations
    :func:`parse_job` checks with. What joins several fields (a transition shorter than a line, at
    least 4 samples a line, the table's size, Q below Nyquist) is checked by :func:`parse_job` only."""
    props = {"scan": section_schema(Scan), "control": section_schema(Control),
             "planner": section_schema(Planner), "learning": section_schema(Learning)}
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": "scanctl scan job",
            "type": "object", "properties": props, "required": ["scan", "control"],
            "additionalProperties": False}
