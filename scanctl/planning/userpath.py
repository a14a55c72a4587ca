"""A user's own scan path from a file (``scan.path``): ``.npz`` with ``t, x, y`` or ``.csv``.

The samples are about ``scan.center``. The CSV has three columns ``t, x, y`` (s, m, m; a header
line of names is allowed, ``#`` starts a comment). Samples need not fall on the control ticks:
the path is a cubic spline through them (``scipy.interpolate.CubicSpline``, C² and exact on the
samples), evaluated on the ticks; it is entered from rest and left to rest as
:mod:`scanctl.planning.patterns` says (a move and a speed-up, the path's first and last
``scan.approach_s / 2`` played slower and not imaged).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from plant_sim.schema import ConfigError
from scanctl.config.job import MAX_RANGE_M, MAX_SAMPLES
from scanctl.planning.patterns import PatternPath

__all__ = ["UserPath", "read_path", "user_pattern"]

FIELD = "scan.path"


class UserPath:
    """The file's samples ``t`` (from 0), ``xy`` (N, 2), and where it came from."""

    def __init__(self, t: np.ndarray, xy: np.ndarray, source: str):
        self.t, self.xy, self.source = t, xy, source

    def sample_at(self, tau: float) -> int:
        """The file's sample nearest the path time ``tau`` (s from its first sample)."""
        return int(np.clip(np.searchsorted(self.t, tau), 0, self.t.size - 1))


def _columns(path: Path) -> np.ndarray:
    if path.suffix == ".npz":
        from plant_sim.files import read_npz

        data = read_npz(path, "path")
        missing = [k for k in ("t", "x", "y") if k not in data]
        if missing:
            raise ConfigError(f"{FIELD}:{missing[0]}", f"array missing from {path} (needs t, x, y)")
        cols = [np.asarray(data[k], float).ravel() for k in ("t", "x", "y")]
        if len({c.size for c in cols}) != 1:
            raise ConfigError(FIELD, f"{path}: t, x and y differ in length")
        return np.stack(cols, axis=1)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(FIELD, f"cannot read {path}: {exc.strerror or exc}") from exc
    rows = []
    for i, line in enumerate(text.splitlines()):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        try:
            vals = [float(v) for v in line.replace(";", ",").split(",")]
        except ValueError:
            if not rows:
                continue  # the header
            raise ConfigError(f"{FIELD}:{i + 1}",
                              f"{path} line {i + 1}: not three numbers: {line!r}") from None
        if len(vals) != 3:
            raise ConfigError(f"{FIELD}:{i + 1}",
                              f"{path} line {i + 1}: needs t, x, y, got {len(vals)} values")
        rows.append(vals)
    return np.array(rows, float).reshape(-1, 3)


def read_path(path: str | Path) -> UserPath:
    """Read and check a path file: finite, ``t`` increasing, within any scanner's range."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(FIELD, f"no such file: {path}")
    a = _columns(path)
    if a.shape[0] < 4:
        raise ConfigError(FIELD, f"{path}: {a.shape[0]} samples, at least 4 are needed")
    if a.shape[0] > MAX_SAMPLES:
        raise ConfigError(FIELD, f"{path}: {a.shape[0]} samples (limit {MAX_SAMPLES:.0e})")
    bad = np.flatnonzero(~np.all(np.isfinite(a), axis=1))
    if bad.size:
        raise ConfigError(f"{FIELD}[{bad[0]}]", f"sample {bad[0]} is not finite")
    t = a[:, 0] - a[0, 0]
    back = np.flatnonzero(np.diff(t) <= 0)
    if back.size:
        raise ConfigError(f"{FIELD}[{back[0] + 1}]", f"sample {back[0] + 1}: t does not increase "
                          f"({a[back[0] + 1, 0]:g} s after {a[back[0], 0]:g} s)")
    far = np.flatnonzero(np.abs(a[:, 1:]).max(axis=1) > MAX_RANGE_M)
    if far.size:
        raise ConfigError(f"{FIELD}[{far[0]}]", f"sample {far[0]} lies {np.abs(a[far[0], 1:]).max():g} m "
                          f"from the centre, beyond any scanner ({MAX_RANGE_M:g} m): SI units (m)")
    return UserPath(t, a[:, 1:], str(path))


def _dominant_hz(t: np.ndarray, xy: np.ndarray) -> float:
    """The strongest line of the path's spectrum (resampled uniformly), DC and the trend left out."""
    n = max(256, min(1 << 16, 4 * t.size))
    tu = np.linspace(0.0, t[-1], n)
    z = np.stack([np.interp(tu, t, xy[:, i]) for i in range(2)], axis=1)
    z = z - z[0] - np.outer(tu / t[-1], z[-1] - z[0])
    P = (np.abs(np.fft.rfft(z, axis=0)) ** 2).sum(axis=1)
    P[0] = 0.0
    k = int(np.argmax(P))
    return max(k, 1) / t[-1]


def user_pattern(up: UserPath) -> PatternPath:
    """The path as a :class:`PatternPath` (its dominant spectral line as the base tone)."""
    from scipy.interpolate import CubicSpline

    cs = CubicSpline(up.t, up.xy, axis=0, bc_type="natural", extrapolate=True)
    f = _dominant_hz(up.t, up.xy)
    return PatternPath("path", float(up.t[-1]), f, (f,), lambda tau: cs(np.clip(tau, 0.0, up.t[-1])),
                       0.5 * float(up.t[-1]), field=FIELD, warp=True)
