"""A job's outcome at the top level: the worst of its frames, named, with its exit code.

The exit codes (``scanctl run``; the daemon's job record carries the same ``outcome``):

==  ===========  ==========================================================================
0   done         every frame ran to its end, nothing clamped, the loop as predicted
1   faulted      a fault (backend, overrun policy), a cancel or Ctrl-C: ramped to 0 V
                 (``cancelled`` / ``interrupted`` for those two)
2   (bad input, before any voltage: :class:`plant_sim.schema.ConfigError`)
3   (a service did not answer)
4   saturated    ran to the end, but some frame's commands were clamped to the amplifier's range
5   supervised   the supervisor stopped a frame (``unstable``) or the sensor over-ranged
                 (``over-range``): the scan is not trustworthy
==  ===========  ==========================================================================

Worst first: 5, 1, 4, 0 (a stop by the supervisor names an instability, the most a user must
know; a fault, then a clamped frame).
"""

from __future__ import annotations

from typing import Any

__all__ = ["EXIT_CODES", "job_outcome", "frame_outcome"]

EXIT_CODES = {"done": 0, "faulted": 1, "cancelled": 1, "interrupted": 1, "saturated": 4, "supervised": 5}
_RANK = {"done": 0, "saturated": 1, "cancelled": 2, "interrupted": 2, "faulted": 3, "supervised": 4}


def frame_outcome(row: dict[str, Any]) -> str:
    """One frame's outcome from its row of ``metrics["frames"]``."""
    if row.get("supervisor"):
        return "supervised"
    if row["state"] == "faulted":
        return "faulted"
    if row["reason"] in ("cancelled", "interrupted"):
        return row["reason"]
    return "saturated" if row.get("saturated") else "done"


def job_outcome(m: dict[str, Any], rows: list[dict[str, Any]], last) -> dict[str, Any]:
    """What the top-level metrics say of the whole job: ``outcome`` and ``exit_code`` (the worst
    frame's), ``worst_frame``, ``saturated`` (any frame's: ``saturated_frames``), the supervisor's
    stop (``supervisor``, with its ``frame``), and, when the sensor over-ranged, the RMS error as
    what it is: a lower bound (``rms_error_lower_bound_m``; ``rms_error_m`` none).

    Parameters
    ----------
    m : the summary of the last frame (:func:`scanctl.runtime.record.summarise`).
    rows : every frame's row.
    last : the last frame's :class:`scanctl.runtime.loop.RunOutcome`.
    """
    outs = [frame_outcome(r) for r in rows] or ["done"]
    if m.get("saturated") and outs[-1] == "done":  # the last frame's commands sat at the limit
        outs[-1] = "saturated"
    worst = max(range(len(outs)), key=lambda i: (_RANK[outs[i]], -i))
    out: dict[str, Any] = {"outcome": outs[worst], "exit_code": EXIT_CODES[outs[worst]],
                           "worst_frame": rows[worst]["frame"] if rows else None}
    sat = [r["frame"] for r in rows if r.get("saturated") or (r is rows[-1] and m.get("saturated"))]
    out["saturated_frames"] = sat
    out["saturated"] = bool(m.get("saturated")) or bool(sat)
    sup = next(({**r["supervisor"], "frame": r["frame"]} for r in rows if r.get("supervisor")), None)
    out["supervisor"] = sup
    if sup is not None and sup["rule"] == "over-range":
        out["rms_error_lower_bound_m"] = m["rms_error_m"]
        out["rms_error_m"] = {"x": None, "y": None}
    return out
