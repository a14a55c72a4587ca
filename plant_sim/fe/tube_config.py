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
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from plant_sim.files import shipped_configs
from plant_sim.hysteresis import Creep, Hysteresis, parse_creep, parse_hysteresis
from plant_sim.schema import (
    ConfigError,
    check_keys,
    choice,
    integer,
    load_yaml,
    mapping,
    number,
    optional,
    parse_section,
    positive,
    read_yaml,
    real,
    setting,
    vector,
    whole,
)

__all__ = ["QUADRANTS", "Tube", "Holder", "Mesh", "TubeConfig", "MAX_MISALIGN_DEG", "MAX_ELEMENTS",
           "MATERIAL_KEYS", "TUBE_LENGTH_M", "TUBE_DIAMETER_M", "TUBE_WALL_M", "plausible",
           "default_materials_path", "load_materials", "parse_tube_config", "load_tube_config"]

QUADRANTS = ("x+", "y+", "x-", "y-")  # counter-clockwise from +x: the order of quadrant_offsets_deg


@dataclass(frozen=True)
class Tube:
    length: float
    outer_diameter: float
    wall: float
    material: str
    electrode_gap_deg: float = 5.0
    eccentricity: tuple[float, float] = (0.0, 0.0)
    poling: str = "inward"
    electrode_rotation_deg: float = 0.0
    quadrant_offsets_deg: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    drive_imbalance: tuple[float, float] = (0.0, 0.0)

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


MAX_MISALIGN_DEG = 10.0  # a misaligned electrode pattern, not a differently designed tube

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


# What a piezo tube of a scanning probe microscope can be (catalogue tubes are 10-100 mm long,
# 2-20 mm across, walls of 0.3-2 mm): a value outside these by a factor of 10 is a unit mistake.
TUBE_LENGTH_M = (1e-3, 0.5)
TUBE_DIAMETER_M = (0.2e-3, 0.2)
TUBE_WALL_M = (20e-6, 20e-3)


def plausible(value: Any, field: str, lo: float, hi: float) -> float:
    """A positive length within ``[lo, hi]`` m; outside, the error says configs are in SI units."""
    x = positive(value, field)
    if not lo <= x <= hi:
        raise ConfigError(field, f"{x:g} m is not a plausible size for a tube scanner ({lo:g} to {hi:g} m): "
                          f"configs are in SI units (m, not mm: 30 mm is 0.030)")
    return x


def _tube(raw: Any, materials: dict[str, dict[str, float]]) -> Tube:
    f = "tube"
    raw = mapping(raw, f)
    check_keys(
        raw, f, {"length", "outer_diameter", "wall", "material"},
        {"electrode_gap_deg", "eccentricity", "poling", "electrode_rotation_deg",
         "quadrant_offsets_deg", "drive_imbalance"},
    )
    length = plausible(raw["length"], "tube.length", *TUBE_LENGTH_M)
    od = plausible(raw["outer_diameter"], "tube.outer_diameter", *TUBE_DIAMETER_M)
    wall = plausible(raw["wall"], "tube.wall", *TUBE_WALL_M)
    if wall >= 0.5 * od:
        raise ConfigError("tube.wall", f"must be less than the outer radius {0.5 * od:g} m, got {wall:g}")
    mat = raw["material"]
    if not isinstance(mat, str) or mat not in materials:
        known = ", ".join(sorted(materials))
        raise ConfigError("tube.material", f"unknown material {mat!r} (known: {known})")
    gap = number(raw.get("electrode_gap_deg", 5.0), "tube.electrode_gap_deg", lo=0.0, hi=30.0, lo_open=True)
    ecc = vector(raw.get("eccentricity", [0.0, 0.0]), "tube.eccentricity", 2)
    if math.hypot(*ecc) >= wall:
        raise ConfigError(
            "tube.eccentricity",
            f"offset {math.hypot(*ecc):g} m must be smaller than the wall {wall:g} m",
        )
    poling = choice(raw.get("poling", "inward"), "tube.poling", ("inward", "outward"))
    rot = number(raw.get("electrode_rotation_deg", 0.0), "tube.electrode_rotation_deg",
                 lo=-MAX_MISALIGN_DEG, hi=MAX_MISALIGN_DEG)
    offs = vector(raw.get("quadrant_offsets_deg", [0.0] * 4), "tube.quadrant_offsets_deg", 4)
    for q, o in enumerate(offs):
        number(o, f"tube.quadrant_offsets_deg[{q}]", lo=-MAX_MISALIGN_DEG, hi=MAX_MISALIGN_DEG)
    for q, (name, o) in enumerate(zip(QUADRANTS, offs, strict=True)):
        nxt = QUADRANTS[(q + 1) % 4]
        g = gap + offs[(q + 1) % 4] - o
        if g <= 0.0:
            raise ConfigError(
                "tube.quadrant_offsets_deg",
                f"the gap between {name} and {nxt} would be {g:g} deg (electrode_gap_deg {gap:g} "
                f"+ {offs[(q + 1) % 4]:g} - {o:g}); it must stay > 0: quadrants may not touch or overlap",
            )
    imb = vector(raw.get("drive_imbalance", [0.0, 0.0]), "tube.drive_imbalance", 2)
    for i, d in enumerate(imb):
        number(d, f"tube.drive_imbalance[{i}]", lo=-1.0, hi=1.0)
    return Tube(length, od, wall, mat, gap, ecc, poling, rot, offs, imb)


def _holder(raw: Any, tube: Tube) -> Holder | None:
    return None if raw is None else parse_section(Holder, raw, "holder")


def _mesh(raw: Any) -> Mesh:
    return parse_section(Mesh, raw, "mesh")


def parse_tube_config(raw: Any, *, materials_path: Path | None = None, source: str = "") -> TubeConfig:
    """Validate a raw mapping (from YAML) into a :class:`TubeConfig`."""
    raw = mapping(raw, "")
    check_keys(raw, "", {"tube"}, {"holder", "mesh", "modes", "damping", "hysteresis", "creep"})
    materials = load_materials(materials_path or default_materials_path())
    tube = _tube(raw["tube"], materials)
    nonlinear = {}
    for key, parse in (("hysteresis", parse_hysteresis), ("creep", parse_creep)):
        section = raw.get(key)
        parse(section, key)  # checked now: a bad value fails at load, naming the field
        nonlinear[key] = None if section is None else json.loads(json.dumps(dict(section)))
    return TubeConfig(
        tube=tube,
        holder=_holder(raw.get("holder"), tube),
        mesh=_mesh(raw.get("mesh")),
        modes=integer(raw.get("modes", 12), "modes", lo=1, hi=100),
        damping=number(raw.get("damping", 0.005), "damping", lo=0.0, hi=0.5),
        material_data=dict(materials[tube.material]),
        source=source,
        **nonlinear,
    )


def load_tube_config(path: str | Path) -> TubeConfig:
    """Read and validate a tube YAML; ``materials.yaml`` beside it wins over the default."""
    path = Path(path)
    raw = read_yaml(path, "config")
    local = path.parent / "materials.yaml"
    return parse_tube_config(raw, materials_path=local if local.exists() else None, source=path.read_text())
