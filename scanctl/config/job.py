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
      late_retries: 3              # real time: frames the timing kicked, played again (never learned from)
      reset: false                 # true: start over, not from the stored learned table

``scan.frames: K`` (default 1) plays the scan K times; with ``learning.mode: ilc`` the tables
are learned between frames (:mod:`scanctl.learning`).

Beyond the raster, ``scan.pattern: spiral | lissajous | cycloid`` (with the section of that name)
or ``scan.path: FILE`` (a user's own x/y(t), ``.npz`` with ``t, x, y`` or ``.csv`` with columns
``t, x, y``) plays a smooth pattern; ``scan.range`` is then the image's frame, ``scan.approach_s``
the entry and exit from and back to rest, and ``lines``, ``fast_axis_hz``, ``transition_s`` and
``range_mode`` belong to the raster alone::

    scan: {range: [10.0e-6, 10.0e-6], pattern: spiral}
    spiral:
      frequency_hz: 250            # revolutions per second (linear: at the outer radius)
      pitch_m: 0.2e-6              # or revolutions: 25
      velocity: angular            # angular (constant angular velocity) | linear
      radius_m: 5.0e-6             # default: half the smaller side of scan.range
    lissajous: {fx_hz: 260, fy_hz: 250, phase_deg: 90}   # or frame_s + resolution
    cycloid: {frequency_hz: 250, pitch_m: 0.2e-6}        # radius_m: default range[1] / 2
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, replace
from fractions import Fraction
from pathlib import Path
from typing import Any

from plant_sim.schema import (
    ConfigError,
    Parse,
    flag,
    mapping,
    one_of,
    optional,
    parse_section,
    read_yaml,
    real,
    section,
    section_schema,
    setting,
    to_builtins,
    typed,
    vector,
    whole,
)

__all__ = ["MODES", "RANGE_MODES", "PATTERNS", "VELOCITIES", "Spiral", "Lissajous", "Cycloid",
           "MAX_RANGE_M", "STEPS", "MAX_SAMPLES", "MAX_FRAMES", "LEARNING_MODES",
           "Scan", "Control", "Planner", "Learning", "Job", "parse_job", "load_job", "job_schema"]

MODES = ("uncompensated", "feedforward", "feedback", "2dof")
RANGE_MODES = ("image", "path")
STEPS = ("gevrey", "polynomial")
LEARNING_MODES = ("none", "ilc")
PATTERNS = ("raster", "spiral", "lissajous", "cycloid", "path")
VELOCITIES = ("angular", "linear")
RASTER_ONLY = ("lines", "fast_axis_hz", "transition_s")
MIN_SAMPLES_PER_PERIOD = 8  # a pattern's fastest tone: fewer samples a period and the ZOH shapes it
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
_LENGTH = real(lo=0.0, hi=MAX_RANGE_M, lo_open=True)


def _path_file(value: Any, field_: str) -> str:
    if not isinstance(value, str) or not value.endswith((".npz", ".csv")):
        raise ConfigError(field_, f"must be the path of a .npz (t, x, y) or .csv (t, x, y) file, "
                          f"got {value!r}")
    return value


typed(_path_file, {"type": "string", "pattern": r".+\.(npz|csv)$"})


class _RasterDefaults:
    lines = fast_axis_hz = transition_s = None
    range_mode = "image"


_RASTER_DEFAULTS = _RasterDefaults()


def _one_of_two(obj: Any, a: str, b: str, field_: str) -> None:
    if (getattr(obj, a) is None) == (getattr(obj, b) is None):
        raise ConfigError(f"{field_}.{a}", f"give exactly one of {a} and {b}")


@dataclass(frozen=True)
class Spiral:
    """The job's ``spiral`` section: an Archimedean spiral from the centre out (SI units)."""

    frequency_hz: float = setting(parse=_POSITIVE,
                                  doc="revolutions per second (linear: at the outer radius), Hz")
    pitch_m: float | None = setting(None, optional(_LENGTH), "radial distance between turns, m")
    revolutions: float | None = setting(None, optional(real(lo=1.0)), "number of turns (instead of pitch_m)")
    velocity: str = setting("angular", one_of(*VELOCITIES), "angular: constant angular velocity; linear: "
                            "constant tip speed (the outer turn's) from inner_radius_m out")
    radius_m: float | None = setting(None, optional(_LENGTH), "outer radius, m (default: half the smaller "
                                     "side of scan.range)")
    inner_radius_m: float | None = setting(None, optional(_LENGTH), "linear: where the spiral starts, m "
                                           "(default: a quarter of the radius; not imaged inside)")

    def check(self, field_: str) -> None:
        _one_of_two(self, "pitch_m", "revolutions", field_)
        if self.velocity == "angular" and self.inner_radius_m is not None:
            raise ConfigError(f"{field_}.inner_radius_m", "only for velocity: linear")

    def radius(self, scan: Scan) -> float:
        return self.radius_m if self.radius_m is not None else 0.5 * min(scan.range)

    def inner(self, scan: Scan) -> float:
        """Where the spiral starts: 0 (angular), else ``inner_radius_m`` or a quarter of the radius."""
        if self.velocity == "angular":
            return 0.0
        return self.inner_radius_m if self.inner_radius_m is not None else 0.25 * self.radius(scan)

    def pitch(self, scan: Scan) -> float:
        R, r0 = self.radius(scan), self.inner(scan)
        return self.pitch_m if self.pitch_m is not None else (R - r0) / self.revolutions

    def imaging_s(self, scan: Scan) -> float:
        """Angular: ``n / f``; linear at tip speed ``v = 2π f R``: the arc ``π (R² - r0²) / p`` over v."""
        R, r0, p = self.radius(scan), self.inner(scan), self.pitch(scan)
        if self.velocity == "angular":
            return R / p / self.frequency_hz
        return math.pi * (R**2 - r0**2) / p / (2 * math.pi * self.frequency_hz * R)

    def tones_hz(self, scan: Scan) -> tuple[float, ...]:
        """The revolution rate (linear: the outer and, fastest, the inner turn's)."""
        if self.velocity == "angular":
            return (self.frequency_hz,)
        return (self.frequency_hz, self.frequency_hz * self.radius(scan) / self.inner(scan))


@dataclass(frozen=True)
class Lissajous:
    """The job's ``lissajous`` section: ``x ∝ sin(2π fx t + φ)``, ``y ∝ sin(2π fy t)`` over the frame."""

    fx_hz: float | None = setting(None, optional(_POSITIVE), "x tone, Hz")
    fy_hz: float | None = setting(None, optional(_POSITIVE), "y tone, Hz")
    phase_deg: float = setting(90.0, real(-360.0, 360.0), "phase of x against y, degrees")
    frame_s: float | None = setting(None, optional(_POSITIVE), "imaging time, s (default: the pattern's "
                                    "period 1/gcd(fx, fy); with resolution it chooses the tones)")
    resolution: int | None = setting(None, optional(whole(4, 10_000)),
                                     "pixels a side the frame must resolve (with frame_s, instead of "
                                     "the tones)")

    def check(self, field_: str) -> None:
        if self.resolution is not None:
            if self.frame_s is None or self.fx_hz is not None or self.fy_hz is not None:
                raise ConfigError(f"{field_}.resolution", "goes with frame_s and without fx_hz, fy_hz")
        elif self.fx_hz is None or self.fy_hz is None:
            raise ConfigError(f"{field_}.fx_hz", "give fx_hz and fy_hz, or frame_s and resolution")
        else:
            self.base_hz(field_)

    def tones_hz(self, scan: Scan | None = None) -> tuple[float, float]:
        """``(fx, fy)``; from ``frame_s`` and ``resolution``: ``fx = n / T``, ``fy = (n - 1) / T``
        with ``n = ceil(π N / 4)``. A Lissajous frame of tones ``n, n - 1`` times ``1/T`` crosses
        the frame ``2n`` times a side, its widest gap (at the centre, where the sine is fastest) is
        ``π/2`` times the mean ``R / 2n``: ``n >= π N / 4`` keeps it within the pixel pitch ``R/N``
        (Tuma et al., IEEE/ASME TMECH 2013, design of Lissajous scans by frame rate and resolution)."""
        if self.resolution is None:
            return self.fx_hz, self.fy_hz
        n = max(2, math.ceil(math.pi * self.resolution / 4))
        return n / self.frame_s, (n - 1) / self.frame_s

    def base_hz(self, field_: str = "lissajous") -> float:
        """The frame rate ``f0``: ``fx = p f0``, ``fy = q f0`` with whole p, q (the pattern's period)."""
        fx, fy = self.tones_hz()
        r = Fraction(fx / fy).limit_denominator(10_000)
        if abs(r.numerator / r.denominator - fx / fy) > 1e-9 * fx / fy:
            raise ConfigError(f"{field_}.fy_hz", f"fx_hz / fy_hz = {fx / fy:.12g} is not a ratio of whole "
                              f"numbers up to 10000: the pattern would never repeat")
        return fx / r.numerator

    def imaging_s(self, scan: Scan | None = None) -> float:
        return self.frame_s if self.frame_s is not None else 1.0 / self.base_hz()


@dataclass(frozen=True)
class Cycloid:
    """The job's ``cycloid`` section: a circle whose centre drifts along x across the frame."""

    frequency_hz: float = setting(parse=_POSITIVE, doc="revolutions per second, Hz")
    pitch_m: float | None = setting(None, optional(_LENGTH), "x drift per revolution, m")
    revolutions: float | None = setting(None, optional(real(lo=1.0)), "number of turns (instead of pitch_m)")
    radius_m: float | None = setting(None, optional(_LENGTH),
                                     "circle radius, m (default: half of scan.range[1])")

    def check(self, field_: str) -> None:
        _one_of_two(self, "pitch_m", "revolutions", field_)

    def radius(self, scan: Scan) -> float:
        return self.radius_m if self.radius_m is not None else 0.5 * scan.range[1]

    def turns(self, scan: Scan) -> float:
        return self.revolutions if self.revolutions is not None else scan.range[0] / self.pitch_m

    def imaging_s(self, scan: Scan) -> float:
        return self.turns(scan) / self.frequency_hz

    def tones_hz(self, scan: Scan) -> tuple[float, ...]:
        return (self.frequency_hz,)


PATTERN_SECTIONS = {"spiral": Spiral, "lissajous": Lissajous, "cycloid": Cycloid}


@dataclass(frozen=True)
class Scan:
    """The job's ``scan`` section: the raster (SI units)."""

    range: tuple[float, float] = setting(parse=_pair(True), doc="full range x (slow) and y (fast), m "
                                         "(a pattern's: the image frame)")
    lines: int | None = setting(None, optional(whole(lo=2)), "number of x positions (raster: required)")
    fast_axis_hz: float | None = setting(None, optional(_POSITIVE), "triangle frequency of y, Hz "
                                         "(raster: required)")
    transition_s: float | None = setting(None, optional(_POSITIVE), "each x step / y velocity reversal, s "
                                         "(raster: required)")
    center: tuple[float, float] = setting((0.0, 0.0), _pair(False), "centre of the raster, m")
    approach_s: float | None = setting(None, optional(_POSITIVE), "move from rest to the start and back, s")
    range_mode: str = setting("image", one_of(*RANGE_MODES),
                              "image: range is the imaged region; path: the sharp triangle's")
    frames: int = setting(1, whole(1, MAX_FRAMES), "how many times the scan is played (learning between)")
    pattern: str = setting("raster", one_of(*PATTERNS), "raster | spiral | lissajous | cycloid | path "
                           "(path: scan.path's own x/y(t))")
    path: str | None = setting(None, optional(_path_file), "a user's own path: .npz (t, x, y) or .csv "
                               "(t, x, y columns), SI units; relative to the job file")

    @property
    def is_raster(self) -> bool:
        return self.pattern == "raster"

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
        if not self.is_raster:
            for k in (*RASTER_ONLY, "range_mode"):
                if getattr(self, k) != getattr(_RASTER_DEFAULTS, k):
                    raise ConfigError(f"{field_}.{k}",
                                      f"belongs to the raster, not to pattern: {self.pattern}")
            if (self.pattern == "path") != (self.path is not None):
                raise ConfigError(f"{field_}.path" if self.path is not None else f"{field_}.pattern",
                                  "scan.path goes with pattern: path (leave pattern out), and only with it")
            return
        if self.path is not None:
            raise ConfigError(f"{field_}.path", "a user path is pattern: path, not a raster")
        for k in RASTER_ONLY:
            if getattr(self, k) is None:
                raise ConfigError(f"{field_}.{k}", "required key is missing (pattern: raster)")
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
    late_retries: int = setting(3, whole(0, 100),
                                "real time: how many late frames (kicked by the loop's timing; never learned "
                                "from) the job plays again with the same tables, in all; the next one stops "
                                "learning")
    reset: bool = setting(False, flag, "true: start from the planned table, not from a stored learned one")

    def cutoff_hz(self, rate_hz: float) -> float:
        """Q's cutoff at control rate ``rate_hz``: ``q_cutoff_hz``, else ``0.24 rate_hz``."""
        return self.q_cutoff_hz if self.q_cutoff_hz is not None else 0.24 * rate_hz


def _scan(raw: Any, field_: str) -> Scan:
    """The ``scan`` section; a ``path`` without a ``pattern`` is the user's path."""
    if isinstance(raw, dict) and raw.get("path") is not None and "pattern" not in raw:
        raw = {**raw, "pattern": "path"}
    return parse_section(Scan, raw, field_)


def _scan_schema() -> dict[str, Any]:
    scan = section_schema(Scan)
    # the raster's own keys are required for the raster (pattern left out or raster) only
    scan["anyOf"] = [{"properties": {"pattern": {"const": "raster"}}, "required": list(RASTER_ONLY)},
                     {"properties": {"pattern": {"enum": [p for p in PATTERNS if p != "raster"]}},
                      "required": ["pattern"]},
                     {"required": ["path"]}]
    return scan


typed(_scan, _scan_schema())


def _pattern_section(cls: type) -> Parse:
    """Parser of a pattern's section (a mapping; whether it belongs is :func:`parse_job`'s)."""
    return typed(lambda v, f: parse_section(cls, v, f), section_schema(cls, nullable=False))


@dataclass(frozen=True)
class Job:
    """A scan job (a file or a message): what to scan and how. The sections are declared here, once;
    :func:`parse_job` adds the rules that join them."""

    scan: Scan = setting(parse=_scan, doc="what to scan: the raster, a pattern or a user's path")
    control: Control = setting(parse=section(Control), doc="how: the control mode and the rate")
    planner: Planner = setting(parse=section(Planner), doc="the feedforward planner",
                               default_factory=Planner)
    learning: Learning = setting(parse=section(Learning), doc="learning across frames",
                                 default_factory=Learning)
    spiral: Spiral | None = setting(None, _pattern_section(Spiral), "the spiral (scan.pattern: spiral)")
    lissajous: Lissajous | None = setting(None, _pattern_section(Lissajous),
                                          "the Lissajous figure (scan.pattern: lissajous)")
    cycloid: Cycloid | None = setting(None, _pattern_section(Cycloid), "the cycloid (scan.pattern: cycloid)")

    @property
    def pattern(self) -> Spiral | Lissajous | Cycloid | None:
        """The section of ``scan.pattern`` (None for the raster and a user path)."""
        return getattr(self, self.scan.pattern, None) if self.scan.pattern in PATTERN_SECTIONS else None

    def to_dict(self) -> dict[str, Any]:
        """All fields, defaults filled in (:func:`~plant_sim.schema.to_builtins`): parsing this
        gives the same job back. Unset optional keys (``None``) of ``scan`` and of the pattern
        sections, and absent pattern sections, are left out."""
        d = {k: v for k, v in to_builtins(self).items() if v is not None}
        scan = d["scan"]
        for k in ("approach_s", "path", *RASTER_ONLY):
            if scan[k] is None:
                del scan[k]
        for name in PATTERN_SECTIONS:
            if name in d:
                d[name] = {k: v for k, v in d[name].items() if v is not None}
        return d

    def hash(self) -> str:
        """First 16 hex digits of the sha256 of the canonical JSON of :meth:`to_dict`.

        ``learning.reset`` is left out: a job that starts over is the same job, and the learned
        table it leaves is the next identical job's start (:mod:`scanctl.learning.store`).
        ``scan.frames: 1``, a default ``learning`` section and a default ``learning.worse_factor``
        or ``learning.late_retries`` are left out too, so a job that does not use them keeps the hash
        it had before they existed."""
        d = self.to_dict()
        if d["scan"]["frames"] == 1:
            del d["scan"]["frames"]
        if d["scan"]["pattern"] == "raster":  # every raster job keeps the hash it had before patterns
            del d["scan"]["pattern"]
        if self.scan.path is not None:  # a user path is its file's content, not its name
            d["scan"]["path"] = _file_digest(self.scan.path)
        # reset left out, and a default worse_factor or late_retries (added later: the jobs before
        # them keep their hash)
        later = {"worse_factor": Learning().worse_factor, "late_retries": Learning().late_retries}
        d["learning"] = {k: v for k, v in d["learning"].items()
                         if k != "reset" and (k not in later or later[k] != v)}
        if d["learning"] == {k: v for k, v in vars(Learning()).items() if k != "reset" and k not in later}:
            del d["learning"]
        blob = json.dumps(d, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _file_digest(path: str) -> str:
    try:
        return "sha256:" + hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]
    except OSError:
        return path  # not readable here: the planner names the problem


def _check_patterns(raw: Mapping[str, Any], job: Job) -> None:
    """The pattern's section (and only that one) is there, its sampling and size within bounds."""
    scan, control = job.scan, job.control
    for name in PATTERN_SECTIONS:
        if name in raw and scan.pattern != name:
            raise ConfigError(name, f"this section belongs to scan.pattern: {name}, not {scan.pattern}")
        if scan.pattern == name and name not in raw:
            raise ConfigError(name, f"required section is missing (scan.pattern: {name})")
    sec = job.pattern
    if sec is None:
        return
    name = scan.pattern
    f_max = max(sec.tones_hz(scan))
    if control.rate_hz < MIN_SAMPLES_PER_PERIOD * f_max:
        raise ConfigError("control.rate_hz", f"{control.rate_hz:g} Hz gives "
                          f"{control.rate_hz / f_max:.3g} samples a period of the {name}'s "
                          f"{f_max:g} Hz tone: at least {MIN_SAMPLES_PER_PERIOD} are needed")
    n = sec.imaging_s(scan) * control.rate_hz
    if n > MAX_SAMPLES:
        raise ConfigError(name, f"the {sec.imaging_s(scan):.4g} s {name} at {control.rate_hz:g} Hz needs "
                          f"{n:.3g} samples (limit {MAX_SAMPLES:.0e})")


def parse_job(raw: Any) -> Job:
    """Validate a raw mapping (from YAML or a JSON message) into a :class:`Job`.

    Raises
    ------
    ConfigError
        Naming the dotted field and the reason, for unknown or missing keys, wrong types,
        zero or negative rates, ``lines < 2``, a transition not shorter than a line, an
        unknown control mode, or a job whose table would exceed ``MAX_SAMPLES``.
    """
    job = parse_section(Job, mapping(raw, "job"), "")
    scan, control, learning = job.scan, job.control, job.learning
    if learning.q_cutoff_hz is not None and learning.q_cutoff_hz >= control.rate_hz / 2:
        raise ConfigError("learning.q_cutoff_hz", f"{learning.q_cutoff_hz:g} Hz is not below the Nyquist "
                          f"frequency of control.rate_hz ({control.rate_hz / 2:g} Hz)")
    _check_patterns(raw, job)
    if not scan.is_raster:
        return job
    samples_per_line = scan.line_s * control.rate_hz
    if samples_per_line < 4:
        raise ConfigError("control.rate_hz", f"{control.rate_hz:g} Hz gives {samples_per_line:.2g} "
                          f"samples per line of {scan.line_s:g} s: at least 4 are needed")
    if scan.lines * samples_per_line > MAX_SAMPLES:
        raise ConfigError("scan.lines", f"{scan.lines} lines at {control.rate_hz:g} Hz need "
                          f"{scan.lines * samples_per_line:.3g} samples (limit {MAX_SAMPLES:.0e})")
    return job


def load_job(path: str | Path) -> Job:
    """Read and validate a job file (YAML; JSON is valid YAML). A relative ``learning.model``
    path is taken relative to the job file's folder, as the scanner's model paths are to theirs."""
    job = parse_job(read_yaml(path, "job file"))
    m = job.learning.model
    here = Path(path).resolve().parent
    if m != "design" and not Path(m).is_absolute():
        job = replace(job, learning=replace(job.learning, model=str(here / m)))
    if job.scan.path is not None and not Path(job.scan.path).is_absolute():
        job = replace(job, scan=replace(job.scan, path=str(here / job.scan.path)))
    return job


def job_schema() -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) of a job file or message, from the same declarations
    :func:`parse_job` checks with. What joins several fields (a transition shorter than a line, at
    least 4 samples a line, the table's size, Q below Nyquist) is checked by :func:`parse_job` only."""
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": "scanctl scan job",
            **section_schema(Job, nullable=False)}
