"""What the runtime plays frame after frame: the tables, their updates and the divergence rules.

Frame ``k`` plays :meth:`FrameLearner.tables`; its measured output goes to
:meth:`FrameLearner.observe`, which keeps the best table so far, applies the law
(:class:`scanctl.learning.law.IlcLaw`) and the amplifier limits
(:func:`scanctl.learning.safety.limit_table`), and stops learning — back to the best table, the
frame that stopped it never learned from — on the first of, per axis:

- a frame that **clamped** (a command held at the amplifier's limit: it is not the linear
  system the law inverts, and what it measured is not the table's error);
- a frame worse than the one before by more than ``worse_factor`` on **either** axis (at once: no
  second bad frame; the other axis may be improving);
- a **slow growth**: an axis's RMS error grew two frames in a row (three frames), each beyond
  ``growth_tolerance`` (the sensor noise alone makes the RMS error of a converged loop wander by a
  few per cent).

A frame the loop's **lateness** disturbed measured another system: a command that reaches the
tube late leaves the one before it there longer, a kick of the timing that no other frame
repeats. The runner gives the learning model's prediction of that kick
(:meth:`scanctl.learning.law.IlcLaw.timing_kick`); a frame is late when it raised the frame's RMS
error beyond ``growth_tolerance`` on an axis (or, without a prediction, when a tick was later
than one period), or when a realtime plant process published samples late. A late frame is never
learned from, never judged by the two rules above (it is not "the frame before" of the next one
either), never the best; while learning, it is played again with the same tables, up to
``late_retries`` times in the job, and the next late frame past those stops learning (back to
the best table, as a clamped frame does). A frame that clamped stops learning whether it was
late or not. Lockstep is never late.

(A frame stopped by the loop's supervisor, or by a fault, ends the job: it is never observed.)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from scanctl.learning.law import IlcLaw
from scanctl.learning.safety import limit_table

__all__ = ["Best", "FrameLearner"]


@dataclass
class Best:
    """The table of the best frame so far: its number (from 1), score and tables."""

    frame: int
    score_m: float
    u_ff: np.ndarray
    ref: np.ndarray
    dr: np.ndarray


class FrameLearner:
    """The tables of every frame of a job, learned or not.

    Parameters
    ----------
    law : the learning law, or ``None`` (the same tables every frame).
    u0, r0 : (N, 2) the planned feedforward (V) and reference (m) of the job's mode.
    limit_v : the commanded range (V).
    max_step_v : the largest feedforward change between samples (V): slew limit × period.
    growth_tolerance : a frame is worse than the one before only beyond this fraction.
    start : ``(u_ff, ref)`` of a learned table to start from, else the planned tables.
    worse_factor : a frame worse than the one before by more than this on either axis stops learning.
    late_retries : how many late frames the job plays again (in all); the next one stops learning.
    """

    def __init__(self, law: IlcLaw | None, u0: np.ndarray, r0: np.ndarray, limit_v: float, max_step_v: float,
                 growth_tolerance: float, start: tuple[np.ndarray, np.ndarray] | None = None,
                 worse_factor: float = 1.5, late_retries: int = 3):
        self.law, self.u0, self.r0 = law, np.asarray(u0, float), np.asarray(r0, float)
        self.limit_v, self.max_step_v, self.tol = float(limit_v), float(max_step_v), float(growth_tolerance)
        self.learning = law is not None
        self.stop_reason: str | None = None
        self.best: Best | None = None
        self.worse_factor = float(worse_factor)
        self.late_retries = int(late_retries)
        self.scores: list[float] = []  # of the frames judged (never a late one), in order
        self.axis_scores: list[tuple[float, float]] = []
        self.judged: list[int] = []  # their numbers
        self.learned_from: list[int] = []
        self.retried: list[int] = []  # late frames played again
        self.late_frames: list[int] = []  # every frame that was late
        self.late_why = ""  # why the last one was
        self.clipped_total = 0
        self.started_from_table = start is not None
        if start is None:
            self.dr = np.zeros_like(self.r0)
            self._set(self.u0, self.r0)
        else:
            self.dr = np.asarray(start[1], float) - self.r0
            self._set(np.asarray(start[0], float), np.asarray(start[1], float))

    def _set(self, u: np.ndarray, r: np.ndarray) -> None:
        self.u, self.clipped = limit_table(u, self.limit_v, self.max_step_v)
        self.clipped_total += self.clipped
        self.r = r

    def tables(self) -> tuple[np.ndarray, np.ndarray]:
        """``(u_ff, ref)`` of the next frame, within the amplifier's range and slew limit."""
        return self.u, self.r

    def observe(self, frame: int, w: np.ndarray, score_m: tuple[float, float] | float, last: bool = False,
                clamped: int = 0, late_ticks: int = 0, late_max_s: float = 0.0,
                plant_late: int = 0, kick_m: tuple[float, float] | None = None) -> dict[str, Any]:
        """The frame just played: its measured output and its score; decides the next tables.

        Parameters
        ----------
        frame : its number, from 1.
        w : (N, 2) the measured output of the whole frame (m).
        score_m : its RMS error per axis ``(x, y)`` over the active samples (m); the best frame is
            the one of least ``sqrt(x² + y²)`` (a single number: that combined score, both axes alike).
        last : no frame follows (nothing to update).
        clamped : commands the driver clamped in the frame.
        late_ticks : the frame's ticks later than one period (real time).
        late_max_s : how late its latest tick was (s).
        plant_late : the samples a plant process published later than one period, or never
            (real time): late too, on the plant's side.
        kick_m : the RMS per axis (m, active samples) of the output the frame's lateness added, as
            the learning model predicts it (:meth:`scanctl.learning.law.IlcLaw.timing_kick`); the
            frame is late when it raised the RMS error beyond ``growth_tolerance`` on an axis.
            ``None`` (no prediction): late when a tick was later than one period.

        Returns what was done: ``{"learning": "updated" | "stopped" | "retried" | "off" | "done",
        "clipped_samples": ...}`` (the samples of the *played* table the limits changed);
        ``retried``: a late frame, to be played again with the same tables (:meth:`tables`).
        """
        played_clipped = self.clipped
        if np.ndim(score_m) == 0:  # one combined score: both axes alike
            sx = sy = float(score_m) / np.sqrt(2.0)
        else:
            sx, sy = (float(v) for v in score_m)
        late = _late_why(frame, (sx, sy), self.tol, late_ticks, late_max_s, plant_late, kick_m)
        if late is not None and not clamped:  # a clamped frame stops learning, late or not
            return {"learning": self._late(frame, late), "clipped_samples": played_clipped}
        score = float(np.hypot(sx, sy))
        self.scores.append(score)
        self.axis_scores.append((sx, sy))
        self.judged.append(frame)
        if clamped == 0 and (self.best is None or score < self.best.score_m):
            self.best = Best(frame, score, self.u, self.r, self.dr)
        action = "off"
        if self.learning:
            why = self._stop_rule(frame, clamped)
            if why is not None:
                self._stop(why)
                action = "stopped"
            elif last:
                action = "done"
            else:
                e = self.r0 - w
                self.dr, du = self.law.update(self.dr, e)
                self._set(self.u0 + du, self.r0 + self.dr)
                self.learned_from.append(frame)
                action = "updated"
        return {"learning": action, "clipped_samples": played_clipped}

    def _late(self, frame: int, why: str) -> str:
        """A late frame (see the module docstring; ``why``: what was late): ``retried`` while
        learning and a retry is left, else ``stopped`` (learning stops here) or ``off``. Never
        scored, never the best."""
        self.late_frames.append(frame)
        self.late_why = why
        if not self.learning:
            return "off"
        if len(self.retried) < self.late_retries:
            self.retried.append(frame)
            return "retried"
        self._stop(f"{why}, {len(self.retried)} late frames played again already (learning.late_retries: "
                   f"{self.late_retries}); a late frame measures the loop's timing, never learned from")
        return "stopped"

    def _stop(self, why: str) -> None:
        """Learning stops: back to the best table so far (the planned tables if no frame was clean)."""
        b = self.best
        back = "" if b is None else f"back to the table of frame {b.frame} ({b.score_m * 1e9:.3f} nm), "
        self.stop_reason = f"{why}: {back}learning stopped"
        self.learning = False
        if b is not None:
            self.dr = b.dr
            self._set(b.u_ff, b.ref)
        else:  # no clean frame at all: the planned tables
            self.dr = np.zeros_like(self.r0)
            self._set(self.u0, self.r0)

    def _stop_rule(self, frame: int, clamped: int) -> str | None:
        """Why learning stops at this frame (see the module docstring), or ``None``."""
        if clamped:
            return f"frame {frame} clamped {clamped} commands at the amplifier's limit (never learned from)"
        s, f = self.axis_scores, self.judged  # the frames judged: a late one is never "the one before"
        tol, fac = self.tol, self.worse_factor
        for i, ax in enumerate("xy"):
            if len(s) >= 2 and s[-1][i] > fac * s[-2][i]:
                return (f"frame {frame} is {s[-1][i] / s[-2][i]:.2f}x worse than frame {f[-2]} on {ax} "
                        f"({s[-2][i] * 1e9:.3f} -> {s[-1][i] * 1e9:.3f} nm, beyond the factor {fac:g}; "
                        f"never learned from)")
        for i, ax in enumerate("xy"):
            if len(s) >= 3 and s[-1][i] > s[-2][i] * (1 + tol) and s[-2][i] > s[-3][i] * (1 + tol):
                return (f"the RMS error on {ax} grew two frames in a row ({s[-3][i] * 1e9:.3f} -> "
                        f"{s[-2][i] * 1e9:.3f} -> {s[-1][i] * 1e9:.3f} nm, frames {_span(f[-3:])}, "
                        f"beyond the {tol:.0%} tolerance)")
        return None

    def summary(self) -> dict[str, Any]:
        """For the metrics: what the learning did, and why it stopped if it did."""
        b = self.best
        out: dict[str, Any] = {
            "active": self.learning, "stopped": self.stop_reason is not None, "stop_reason": self.stop_reason,
            "best_frame": None if b is None else b.frame, "best_rms_m": None if b is None else b.score_m,
            "clipped_samples": self.clipped_total, "started_from_table": self.started_from_table,
            "learned_from": list(self.learned_from),
            "late_retries": self.late_retries, "retries": len(self.retried),
            "retried_frames": list(self.retried), "late_frames": list(self.late_frames),
        }
        if self.law is not None:
            out.update(gain=self.law.gain, padded_samples=self.law.m,
                       learned_band_hz=self.law.learned_band_hz)
        return out


def _late_why(frame: int, score: tuple[float, float], tol: float, late_ticks: int, late_max_s: float,
              plant_late: int, kick: tuple[float, float] | None) -> str | None:
    """What made frame ``frame`` late (see :meth:`FrameLearner.observe`), or ``None``.

    With a predicted kick ``k`` per axis, the frame's RMS error ``s`` without it would be
    ``sqrt(s² − k²)`` (the kick is not the repeated error: they add in power); the frame is late
    when that raised it by more than ``1 + tol``: ``k² > s² (1 − 1 / (1 + tol)²)``.
    """
    ticks = f"{late_ticks} tick{'s' if late_ticks != 1 else ''} later than one period"
    parts = []
    if kick is not None:
        share = 1.0 - 1.0 / (1.0 + tol) ** 2
        if any(k * k > s * s * share for k, s in zip(kick, score, strict=True)):
            parts.append(f"frame {frame}'s lateness ({ticks}, the latest tick {late_max_s * 1e6:.1f} µs "
                         f"late) kicked it by {kick[0] * 1e9:.3f} / {kick[1] * 1e9:.3f} nm RMS (x / y, "
                         f"predicted by the learning model), beyond the {tol:.0%} growth tolerance of its "
                         f"{score[0] * 1e9:.3f} / {score[1] * 1e9:.3f} nm")
    elif late_ticks:
        parts.append(f"frame {frame} had {ticks} (the latest {late_max_s * 1e6:.1f} µs late)")
    if plant_late:
        parts.append(f"frame {frame} had {plant_late} plant sample{'s' if plant_late > 1 else ''} published "
                     f"later than one period or never")
    return "; ".join(parts) if parts else None


def _span(frames: list[int]) -> str:
    """``1-3`` for frames in a row, else ``3, 5, 6`` (a late frame between them was not judged)."""
    if frames == list(range(frames[0], frames[-1] + 1)):
        return f"{frames[0]}-{frames[-1]}"
    return ", ".join(map(str, frames))
