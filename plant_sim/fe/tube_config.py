"""The tube-assembly config: geometry, material, holder, mesh and modal options (SI units).

Keys of ``tube`` (lengths in m, angles in degrees):

``length``, ``outer_diameter``, ``wall``, ``material``
    Geometry of the tube and its name in ``materials.yaml``.
``electrode_gap_deg``
    Width of each of the four unelectroded gaps between the quadrant electrodes (default 5).
``eccentricity``
    ``[ex, ey]`` offset of the inner bore from the outer cylinder's axis, in the lab (sensor)
    frame. In twin-electrode drive its x->y coupling is second order (~ ex ey / (2 h^2)).
``poling``
    ``inward`` (default) or ``outward``.

Imperfections that couple x and y at first order (all default to a perfect tube):

``electrode_rotation_deg``
    Angle of the whole electrode pattern (all four quadrants together) relative to the lab
    x-y frame in which the bore offset, the clamp and the output (the sensor) are given,
    counter-clockwise about +z. A pattern rotated by ``a`` bends a symmetric tube along ``a``:
    x->y coupling ``tan(a)``. Within +-10 deg (a misalignment, not a different tube).
``quadrant_offsets_deg``
    ``[x+, y+, x-, y-]`` extra angular shift of each quadrant's centre (counter-clockwise),
    added to the rotation: a quadrant mislaid on the tube. Each within +-10 deg, and every gap
    between neighbouring quadrants (``electrode_gap_deg`` + offset of the next quadrant -
    offset of this one) must stay > 0: quadrants may not touch or overlap.
``drive_imbalance``
    ``[dx, dy]`` gain mismatch of the two amplifiers of each axis: electrode x+ gets
    ``(1 + dx) u_x`` and x- gets ``-(1 - dx) u_x`` (likewise y). That is the twin-electrode
    drive plus a common-mode voltage ``dx u_x`` on both x electrodes, which in a symmetric tube
    only extends it axially; with a bore offset the thinner wall side wins and the tube bends
    towards it (first order in ``dx`` times the offset). Each within [-1, 1] (1: only x+ driven,
    at twice the gain).

The tube's nonlinearity (optional top-level sections; absent: linear, as the FE model is), on each
electrode voltage before the linear dynamics (:mod:`plant_sim.hysteresis`):

``hysteresis``
    ``{width, operators, range_v}``: a Prandtl–Ishlinskii operator whose major loop at ±range_v
    (V at the electrodes) is ``width`` of its range wide (weights by the rule of
    :func:`plant_sim.hysteresis.uniform_weights`), or ``{weights: [p_0, …], range_v}`` explicit.
``creep``
    ``{fraction, tau_s: [...]}``: a step creeps by ``fraction`` over the time constants (split
    equally, one relaxation each; or one fraction per time constant).

They do not change the FE model: the cache builds the FE model once and stores the tube with
its nonlinearity as a second file (:func:`plant_sim.cache.build_cached`).

The electrode pattern is modelled in the FE mesh (the element edges in theta fall on the
rotated gaps) and the imbalance in the electrode input patterns (:mod:`plant_sim.fe.fem`).
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from plant_sim.files import shipped_configs
from plant_sim.hysteresis import Creep, Hysteresis, parse_creep, parse_hysteresis
from plant_sim.schema import (
    ConfigError,
    Parse,
    check_keys,
    integer,
    load_yaml,
    mapping,
    number,
    one_of,
    optional,
    parse_section,
    positive,
    read_yaml,
    real,
    schema_of,
    section,
    setting,
    typed,
    vector,
    whole,
)

__all__ = ["QUADRANTS", "Tube", "Holder", "Mesh", "TubeFile", "TubeConfig", "MAX_MISALIGN_DEG",
           "MAX_ELEMENTS", "MATERIAL_KEYS", "TUBE_LENGTH_M", "TUBE_DIAMETER_M", "TUBE_WALL_M", "plausible",
           "default_materials_path", "load_materials", "parse_tube_config", "load_tube_config"]

QUADRANTS = ("x+", "y+", "x-", "y-")  # counter-clockwise from +x: the order of quadrant_offsets_deg


# What a piezo tube of a scanning probe microscope can be (catalogue tubes are 10-100 mm long,
# 2-20 mm across, walls of 0.3-2 mm): a value outside these by a factor of 10 is a unit mistake.
TUBE_LENGTH_M = (1e-3, 0.5)
TUBE_DIAMETER_M = (0.2e-3, 0.2)
TUBE_WALL_M = (20e-6, 20e-3)
MAX_MISALIGN_DEG = 10.0  # a misaligned electrode pattern, not a differently designed tube


def plausible(value: Any, field: str, lo: float, hi: float) -> float:
    """A positive length within ``[lo, hi]`` m; outside, the error says configs are in SI units."""
    x = positive(value, field)
    if not lo <= x <= hi:
        raise ConfigError(field, f"{x:g} m is not a plausible size for a tube scanner ({lo:g} to {hi:g} m): "
                          f"configs are in SI units (m, not mm: 30 mm is 0.030)")
    return x


def _size(bounds: tuple[float, float]) -> Parse:
    return typed(lambda v, f: plausible(v, f, *bounds), {"type": "number", "minimum": bounds[0],
                                                          "maximum": bounds[1]})


def _vector(n: int, lo: float | None = None, hi: float | None = None) -> Parse:
    """Parser of a list of ``n`` numbers, each within ``[lo, hi]`` when given."""
    def parse(value: Any, field: str) -> tuple[float, ...]:
        v = vector(value, field, n)
        if lo is not None:
            for i, x in enumerate(v):
                number(x, f"{field}[{i}]", lo=lo, hi=hi)
        return v
    items = real(lo, hi)
    return typed(parse, {"type": "array", "items": schema_of(items), "minItems": n, "maxItems": n})


def _material(value: Any, field: str) -> Any:
    return value  # its name is checked against the materials file once that is read


typed(_material, {"type": "string"})


@dataclass(frozen=True)
class Tube:
    """The ``tube`` section: geometry, material and electrode pattern (lengths in m, angles in deg)."""

    length: float = setting(parse=_size(TUBE_LENGTH_M), doc="tube length, m")
    outer_diameter: float = setting(parse=_size(TUBE_DIAMETER_M), doc="outer diameter, m")
    wall: float = setting(parse=_size(TUBE_WALL_M), doc="wall thickness, m")
    material: str = setting(parse=_material, doc="the material's name in materials.yaml")
    electrode_gap_deg: float = setting(5.0, real(0.0, 30.0, lo_open=True),
                                       "width of each gap between the quadrant electrodes, deg")
    eccentricity: tuple[float, float] = setting((0.0, 0.0), _vector(2),
                                                "[ex, ey] offset of the bore from the outer axis, m")
    poling: str = setting("inward", one_of("inward", "outward"), "poling direction")
    electrode_rotation_deg: float = setting(0.0, real(-MAX_MISALIGN_DEG, MAX_MISALIGN_DEG),
                                            "rotation of the whole electrode pattern, deg")
    quadrant_offsets_deg: tuple[float, float, float, float] = setting(
        (0.0, 0.0, 0.0, 0.0), _vector(4, -MAX_MISALIGN_DEG, MAX_MISALIGN_DEG),
        "[x+, y+, x-, y-] extra shift of each quadrant's centre, deg")
    drive_imbalance: tuple[float, float] = setting((0.0, 0.0), _vector(2, -1.0, 1.0),
                                                   "[dx, dy] gain mismatch of each axis' two amplifiers")

    def check(self, field: str) -> None:
        r_out = 0.5 * self.outer_diameter
        if self.wall >= r_out:
            raise ConfigError(f"{field}.wall", f"must be less than the outer radius {r_out:g} m, "
                              f"got {self.wall:g}")
        if math.hypot(*self.eccentricity) >= self.wall:
            raise ConfigError(f"{field}.eccentricity", f"offset {math.hypot(*self.eccentricity):g} m must be "
                              f"smaller than the wall {self.wall:g} m")
        gap, offs = self.electrode_gap_deg, self.quadrant_offsets_deg
        for q, (name, o) in enumerate(zip(QUADRANTS, offs, strict=True)):
            nxt, g = QUADRANTS[(q + 1) % 4], gap + offs[(q + 1) % 4] - o
            if g <= 0.0:
                raise ConfigError(
                    f"{field}.quadrant_offsets_deg",
                    f"the gap between {name} and {nxt} would be {g:g} deg (electrode_gap_deg {gap:g} "
                    f"+ {offs[(q + 1) % 4]:g} - {o:g}); it must stay > 0: quadrants may not touch or overlap",
                )

    @property
    def r_out(self) -> float:
        return 0.5 * self.outer_diameter

    @property
    def r_in(self) -> float:
        return 0.5 * self.outer_diameter - self.wall

    def electrode_centres(self) -> dict[str, float]:
        """Lab-frame angle (rad) of each quadrant electrode's centre.

        Nominal (x+ 0, y+ pi/2, x- pi, y- 3 pi/2) plus ``electrode_rotation_deg`` plus the
        quadrant's own ``quadrant_offsets_deg``; every electrode spans
        ``pi/2 - electrode_gap_deg`` about its centre.
        """
        rot = math.radians(self.electrode_rotation_deg)
        return {
            name: 0.5 * math.pi * q + rot + math.radians(off)
            for q, (name, off) in enumerate(zip(QUADRANTS, self.quadrant_offsets_deg, strict=True))
        }


@dataclass(frozen=True)
class Holder:
    """A rigid sample holder bonded to the top face, carrying the sample.

    The holder is a solid cylinder (``mass``, ``height``, ``diameter``) on the top face; the
    sample is a cylinder of ``sample_mass`` and ``sample_height`` on the holder. The output
    point (eq. 8) is the top of the sample on the tube axis.
    """

    mass: float = setting(0.0, real(lo=0.0), "holder body mass, kg")
    height: float = setting(0.0, real(lo=0.0), "holder height, m")
    diameter: float | None = setting(None, optional(real(lo=0.0, lo_open=True)),
                                     "holder diameter, m (default: the tube's outer diameter)")
    sample_mass: float = setting(0.0, real(lo=0.0), "sample mass, kg")
    sample_height: float = setting(0.0, real(lo=0.0), "sample height, m; the output is its top")

    def check(self, field: str) -> None:
        if self.mass + self.sample_mass <= 0.0:
            raise ConfigError(field, "holder.mass + holder.sample_mass must be > 0 (use holder: null "
                              "for a bare tube)")


def _n_theta(value: Any, field: str) -> int:
    n = integer(value, field, lo=8, hi=256)
    if n % 4:
        raise ConfigError(field, f"must be a multiple of 4 (one gap element per quadrant edge), got {n}")
    return n


# 25x the default mesh's 480 elements: Hex2 with u and phi is ~49 DOF an element, and 320 elements
# (16 x 20 x 1) take 0.5 GB with the saddle factorisation, which grows faster than the element count
MAX_ELEMENTS = 12_000


@dataclass(frozen=True)
class Mesh:
    """The ``mesh`` section: elements around, along (graded towards the base) and through."""

    n_theta: int = setting(24, _n_theta, "elements around, a multiple of 4")
    n_z: int = setting(20, whole(2, 400), "elements along the tube")
    n_r: int = setting(1, whole(1, 8), "elements through the wall")
    grading: float = setting(1.5, real(1.0, 3.0), "z = L s^grading: finer towards the clamped base")
    quad_order: int = setting(4, whole(4, 12), "quadrature order (4 suffices for Hex2)")

    def check(self, field: str) -> None:
        n = self.n_theta * self.n_z * self.n_r
        if n > MAX_ELEMENTS:
            raise ConfigError(field, f"{self.n_theta} x {self.n_z} x {self.n_r} = {n} elements (n_theta x "
                              f"n_z x n_r) is more than {MAX_ELEMENTS}: a model that size needs tens of GB "
                              f"and hours; the default 24 x 20 x 1 already has f1 within 0.05 % of converged")


@dataclass(frozen=True)
class TubeConfig:
    tube: Tube
    holder: Holder | None
    mesh: Mesh = field(default_factory=Mesh)
    modes: int = 12
    damping: float = 0.005
    material_data: dict[str, float] = field(default_factory=dict)
    source: str = ""
    hysteresis: dict[str, Any] | None = None  # the checked sections as written (JSON-able)
    creep: dict[str, Any] | None = None

    def to_dict(self) -> dict[str, Any]:
        """What determines the FE model (the nonlinearity does not: see :meth:`content_hash`)."""
        d = asdict(self)
        for key in ("source", "hysteresis", "creep"):
            d.pop(key)
        return d

    @property
    def linear(self) -> bool:
        return self.hysteresis is None and self.creep is None

    def nonlinearity(self) -> tuple[Hysteresis | None, Creep | None]:
        """The tube's hysteresis and creep operators (``None`` where the config has none)."""
        return parse_hysteresis(self.hysteresis), parse_creep(self.creep)

    def content_hash(self, version: str) -> str:
        """Hash of everything that determines the model (config, material data, code version).

        A linear tube hashes as it did before the nonlinear sections existed (its cache entries
        stay valid); the sections count only when present.
        """
        cfg = self.to_dict()
        for key in ("hysteresis", "creep"):
            if getattr(self, key) is not None:
                cfg[key] = getattr(self, key)
        blob = json.dumps({"cfg": cfg, "version": version}, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]

    def fe_part(self) -> TubeConfig:
        """The same tube without its nonlinearity (what the FE model is built from)."""
        return replace(self, hysteresis=None, creep=None)


MATERIAL_KEYS = {
    "density", "c11", "c12", "c13", "c33", "c44", "c66",
    "e31", "e33", "e15", "eps11_rel", "eps33_rel",
}


def default_materials_path() -> Path:
    """The shipped ``materials.yaml`` (see :func:`plant_sim.files.shipped_configs`)."""
    return shipped_configs() / "materials.yaml"


def load_materials(path: Path) -> dict[str, dict[str, float]]:
    """Read a materials file; every entry must have the full stress-charge set."""
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError("tube.material", f"cannot read materials file {path}: {exc}") from exc
    raw = load_yaml(text, str(path))
    raw = mapping(raw, f"materials({path.name})")
    out: dict[str, dict[str, float]] = {}
    for name, entry in raw.items():
        f = f"materials.{name}"
        entry = mapping(entry, f)
        check_keys(entry, f, MATERIAL_KEYS, set())
        vals = {k: number(v, f"{f}.{k}") for k, v in entry.items()}
        for k in ("density", "c11", "c33", "c44", "c66", "eps11_rel", "eps33_rel"):
            positive(vals[k], f"{f}.{k}")
        out[str(name)] = vals
    return out


def _nonlinear(parse: Callable[[Any, str], Any]) -> Parse:
    """Parser of the ``hysteresis`` or ``creep`` section: checked by ``parse``, kept as written
    (JSON-able: the model cache stores it)."""
    def keep(value: Any, field: str) -> dict[str, Any] | None:
        parse(value, field)
        return None if value is None else json.loads(json.dumps(dict(value)))
    return keep


@dataclass(frozen=True)
class TubeFile:
    """A tube config file: the tube, its holder, the mesh, the modal options and nonlinearity."""

    tube: Tube = setting(parse=section(Tube), doc="geometry, material and electrode pattern")
    holder: Holder | None = setting(None, optional(section(Holder)), "sample holder (null: a bare tube)")
    mesh: Mesh = setting(Mesh(), section(Mesh), "FE mesh")
    modes: int = setting(12, whole(1, 100), "modes kept in the modal model")
    damping: float = setting(0.005, real(0.0, 0.5), "modal damping ratio of every mode")
    hysteresis: dict[str, Any] | None = setting(None, _nonlinear(parse_hysteresis),
                                                "Prandtl-Ishlinskii hysteresis (null: linear)")
    creep: dict[str, Any] | None = setting(None, _nonlinear(parse_creep), "creep (null: none)")


def parse_tube_config(raw: Any, *, materials_path: Path | None = None, source: str = "") -> TubeConfig:
    """Validate a raw mapping (from YAML) into a :class:`TubeConfig`."""
    f = parse_section(TubeFile, raw, "")
    materials = load_materials(materials_path or default_materials_path())
    mat = f.tube.material
    if not isinstance(mat, str) or mat not in materials:
        known = ", ".join(sorted(materials))
        raise ConfigError("tube.material", f"unknown material {mat!r} (known: {known})")
    return TubeConfig(tube=f.tube, holder=f.holder, mesh=f.mesh, modes=f.modes, damping=f.damping,
                      material_data=dict(materials[mat]), source=source, hysteresis=f.hysteresis,
                      creep=f.creep)


def load_tube_config(path: str | Path) -> TubeConfig:
    """Read and validate a tube YAML; ``materials.yaml`` beside it wins over the default."""
    path = Path(path)
    raw = read_yaml(path, "config")
    local = path.parent / "materials.yaml"
    return parse_tube_config(raw, materials_path=local if local.exists() else None, source=path.read_text())
