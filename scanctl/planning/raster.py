"""The raster trajectory of paper §3.3 as superposed smooth transitions.

Each axis is a :class:`Track`: a rest value and a sorted list of non-overlapping
:class:`Window` s. Inside window ``j`` (``τ = t - a_j`` in ``[0, T_j)``) the desired output is::

    z(t) = p_j + q_j τ + Δ_j Ψ(τ/T_j) + Δv_j T_j ∫_0^{τ/T_j} Ψ,

a position step ``Δ`` (rest-to-rest x steps, approach, return) and/or a velocity step ``Δv``
(the y reversals ``±v -> ∓v``, run-up ``0 -> v``, run-down ``v -> 0``); ``p_j``, ``q_j`` are the
value and slope entering the window. Between windows ``z`` is exactly linear. By the symmetry
of Ψ the smooth and the ideal (sharp-cornered) raster coincide outside the windows, so the
values entering each window are the ideal raster's closed form: nothing is accumulated and a
long job ends exactly where it was planned to. Evaluation is O(N): one ``searchsorted`` and
the step's derivatives on the samples that fall inside windows.

Time layout (``T`` transition, ``T_a`` approach, ``T_l = 1/(2 f)`` line)::

    [0, T_a]            approach from rest (0, 0) to the start corner (smooth in w_des too)
    t0 = T_a + T/2      ideal start of line 0 (run-up window centred on it)
    t_i = t0 + i T_l    reversal i = 1..L-1: y velocity step and x step, centred on t_i
    t_L                 run-down window centred on it (y comes to rest at the far edge)
    [t_L + T/2, +T_a]   return to rest at (0, 0), then a rest tail of length T
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from scanctl.planning.smoothstep import SmoothStep

__all__ = ["APPROACH_KINDS", "Window", "Track", "Raster", "build_raster"]

APPROACH_KINDS = ("approach", "return")


@dataclass(frozen=True)
class Window:
    """One transition of one axis (all SI: s, m, m/s)."""

    start: float
    duration: float
    value: float  # z entering the window
    slope: float  # ż entering the window
    dpos: float = 0.0  # position step across the window (Δ Ψ)
    dvel: float = 0.0  # velocity step across the window (Δv ∫Ψ)
    kind: str = "step"
    sharp: bool = True  # the ideal raster turns/steps at mid-window; False: the move itself is desired


@dataclass
class Track:
    """One axis: rest value before the first window and the windows, sorted and disjoint."""

    initial: float
    windows: list[Window] = field(default_factory=list)

    def __post_init__(self) -> None:
        w = self.windows
        self._a = np.array([x.start for x in w], float)
        self._T = np.array([x.duration for x in w], float)
        self._p = np.array([x.value for x in w], float)
        self._q = np.array([x.slope for x in w], float)
        self._d = np.array([x.dpos for x in w], float)
        self._dv = np.array([x.dvel for x in w], float)
        self._sharp = np.array([x.sharp for x in w], bool)
        if w and np.any(self._a[1:] < self._a[:-1] + self._T[:-1] * (1 - 1e-12)):
            raise ValueError("track windows overlap or are not sorted")

    def locate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Window index (-1 before the first), local time, and inside-window mask."""
        t = np.asarray(t, float)
        j = np.searchsorted(self._a, t, side="right") - 1
        jj = np.maximum(j, 0)
        tau = t - self._a[jj] if self.windows else np.zeros_like(t)
        inside = (j >= 0) & (tau < self._T[jj]) if self.windows else np.zeros(t.shape, bool)
        return j, tau, inside

    def kinds(self, t: np.ndarray) -> np.ndarray:
        """Kind of the window each time falls in (``""`` between windows)."""
        j, _, inside = self.locate(t)
        names = np.array([w.kind for w in self.windows] + [""], dtype=object)
        return np.where(inside, names[np.where(inside, j, -1)], "")

    def evaluate(self, t: np.ndarray, n_max: int, step: SmoothStep) -> np.ndarray:
        """``(n_max + 1, N)``: ``z^(k)(t)`` for ``k = 0..n_max`` (exact, no numerical integration)."""
        t = np.asarray(t, float)
        out = np.zeros((n_max + 1, t.size))
        out[0] = self.initial
        if not self.windows:
            return out
        j, tau, inside = self.locate(t)
        after = (j >= 0) & ~inside
        ja = j[after]
        ta = tau[after]
        out[0, after] = (self._p[ja] + self._q[ja] * ta + self._d[ja]
                         + self._dv[ja] * (ta - 0.5 * self._T[ja]))
        if n_max >= 1:
            out[1, after] = self._q[ja] + self._dv[ja]
        ji = j[inside]
        if ji.size:
            T = self._T[ji]
            ti = tau[inside]
            s = ti / T
            d, dv = self._d[ji], self._dv[ji]
            if np.any(dv != 0):
                D, F = step.derivatives_and_integral(s, n_max)  # Ψ^(k), ∫Ψ (normalised time)
                out[0, inside] = self._p[ji] + self._q[ji] * ti + d * D[0] + dv * F * T
            else:
                D = step.derivatives(s, n_max)
                out[0, inside] = self._p[ji] + self._q[ji] * ti + d * D[0]
            scale = np.ones_like(T)
            for k in range(1, n_max + 1):
                prev = D[k - 1] / scale  # Ψ^(k-1)(τ) in physical time
                scale = scale * T
                out[k, inside] = d * D[k] / scale + dv * prev
            if n_max >= 1:
                out[1, inside] += self._q[ji]
        return out

    def ideal(self, t: np.ndarray, step: SmoothStep) -> np.ndarray:
        """The ideal raster: sharp corners/steps at mid-window for ``sharp`` windows.

        Non-sharp windows (approach and return) keep their smooth move: there the planned
        motion is what is desired.
        """
        t = np.asarray(t, float)
        if not self.windows:
            return np.full(t.shape, self.initial)
        j, tau, inside = self.locate(t)
        sel = inside & self._sharp[np.maximum(j, 0)]
        z = np.empty(t.shape)
        z[~sel] = self.evaluate(t[~sel], 0, step)[0]
        js, ts = j[sel], tau[sel]
        h = ts - 0.5 * self._T[js]
        z[sel] = (self._p[js] + self._q[js] * ts + self._d[js] * (h >= 0)
                  + self._dv[js] * np.maximum(h, 0.0))
        return z


@dataclass(frozen=True)
class Raster:
    """The two tracks and the line timing of a raster job."""

    x: Track
    y: Track
    t0: float  # ideal start of line 0
    line_s: float
    lines: int
    transition_s: float
    approach_s: float
    duration_s: float
    x_positions: np.ndarray  # staircase values x_0 .. x_{L-1}

    def line_index(self, t: np.ndarray) -> np.ndarray:
        """Line of each time (its ideal interval ``[t0 + i T_l, t0 + (i+1) T_l)``), -1 outside."""
        i = np.floor((np.asarray(t, float) - self.t0) / self.line_s).astype(int)
        return np.where((i >= 0) & (i < self.lines), i, -1)

    def active(self, t: np.ndarray) -> np.ndarray:
        """Constant-velocity tracking sections: inside a line and outside every window."""
        t = np.asarray(t, float)
        i = self.line_index(t)
        loc = t - self.t0 - i * self.line_s
        eps = 1e-9 * self.line_s
        half = 0.5 * self.transition_s
        return (i >= 0) & (loc >= half - eps) & (loc <= self.line_s - half + eps)


def build_raster(
    range_m: tuple[float, float],
    center_m: tuple[float, float],
    lines: int,
    fast_axis_hz: float,
    transition_s: float,
    approach_s: float,
    tail_s: float | None = None,
) -> Raster:
    """The raster of paper §3.3: x staircase (slow) and y triangle (fast), from and to rest.

    Parameters
    ----------
    range_m, center_m : (x, y)
        Full ranges and centre of the raster (m). Line ``i`` has ``x_i = c_x - R_x/2 + i R_x/(L-1)``;
        y runs between ``c_y ∓ R_y/2`` at ``v = R_y / T_l``, upwards on even lines.
    lines : int
        Number of x positions L >= 2.
    fast_axis_hz : float
        Triangle frequency f; a line lasts ``T_l = 1/(2 f)``.
    transition_s : float
        Duration T of every x step and y velocity reversal (< T_l).
    approach_s : float
        Duration of the approach and return moves.
    tail_s : float, optional
        Rest after the return (default: T).
    """
    (rx, ry), (cx, cy) = range_m, center_m
    T, Ta, Tl = float(transition_s), float(approach_s), 0.5 / float(fast_axis_hz)
    if not 0 < T < Tl:
        raise ValueError(f"transition {T} s must be in (0, {Tl}) s")
    tail = T if tail_s is None else float(tail_s)
    v = ry / Tl
    t0 = Ta + 0.5 * T
    x_pos = cx - 0.5 * rx + rx * np.arange(lines) / (lines - 1)
    y_lo, y_hi = cy - 0.5 * ry, cy + 0.5 * ry

    def direction(i: int) -> float:
        return 1.0 if i % 2 == 0 else -1.0

    def far_edge(i: int) -> float:
        return y_hi if i % 2 == 0 else y_lo

    xw = [Window(0.0, Ta, 0.0, 0.0, dpos=float(x_pos[0]), kind="approach", sharp=False)]
    yw = [Window(0.0, Ta, 0.0, 0.0, dpos=y_lo, kind="approach", sharp=False),
          Window(Ta, T, y_lo, 0.0, dvel=v, kind="runup")]
    for i in range(1, lines):
        a = t0 + i * Tl - 0.5 * T
        s = direction(i - 1) * v
        xw.append(Window(a, T, float(x_pos[i - 1]), 0.0, dpos=float(x_pos[i] - x_pos[i - 1]),
                         kind="step"))
        yw.append(Window(a, T, far_edge(i - 1) - 0.5 * s * T, s, dvel=-2.0 * s, kind="reversal"))
    tL = t0 + lines * Tl
    s = direction(lines - 1) * v
    y_end = far_edge(lines - 1)
    yw.append(Window(tL - 0.5 * T, T, y_end - 0.5 * s * T, s, dvel=-s, kind="rundown"))
    ar = tL + 0.5 * T
    xw.append(Window(ar, Ta, float(x_pos[-1]), 0.0, dpos=-float(x_pos[-1]), kind="return",
                     sharp=False))
    yw.append(Window(ar, Ta, y_end, 0.0, dpos=-y_end, kind="return", sharp=False))
    duration = ar + Ta + tail
    return Raster(Track(0.0, xw), Track(0.0, yw), t0, Tl, lines, T, Ta, duration, x_pos)
