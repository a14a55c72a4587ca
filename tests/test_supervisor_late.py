"""The supervisor and a late real-time tick: the envelope rules hold their verdict for
``LATE_HOLD_WINDOWS`` windows after a tick the loop counts as late, the safety rules never do.

A tick later than a period holds the previous command that much longer, a kick the envelope (the
loop that keeps its period) never predicted: the decaying transient must not be taken for a
growing oscillation (held on while it falls, up to ``LATE_HOLD_MAX_WINDOWS``), and a loop still
beyond its envelope once the hold is over, and not falling, still is.
"""

from __future__ import annotations

import numpy as np
from test_supervisor import N_SYN, TS, feed, flat_envelope

import scanctl.runtime.supervisor as sv
from drivers.sim import SimDriver
from plant_sim.chain import SensorSettings
from scanctl.config.controller import ControllerSettings
from scanctl.config.loop import LoopSettings
from scanctl.runtime.loop import ControlLoop

HOLD = int(np.ceil(sv.LATE_HOLD_WINDOWS * 0.5e-3 / TS))


def _kick(at: int) -> np.ndarray:
    """A late tick's kick: a 6 kHz burst of 3 V decaying over 0.3 ms from tick ``at`` (past 3 x the
    0.1 V band over the 0.5 ms window, as measured after a one-period stall at 20 kHz; 0.1 % of it
    left at the end of the hold)."""
    t = (np.arange(N_SYN) - at) * TS
    return np.where(t >= 0, 3.0 * np.exp(-np.clip(t, 0, None) / 0.3e-3) * np.sin(2 * np.pi * 6000 * t), 0.0)


def test_a_late_ticks_kick_is_held_and_a_loop_still_beyond_its_envelope_is_not():
    bx = _kick(1000)
    assert feed(sv.Supervisor(TS, None, flat_envelope(), 150.0), bx) is not None  # without the hold: stopped
    sup = sv.Supervisor(TS, None, flat_envelope(), 150.0)
    assert sup.par[12] == HOLD
    sup.late(1000)
    assert feed(sup, bx) is None
    # a loop that keeps ringing beyond its envelope after the hold is stopped, right after it
    t = np.arange(N_SYN) * TS
    ring = np.where(np.arange(N_SYN) >= 1000, np.sin(2 * np.pi * 6000 * t), 0.0)
    sup = sv.Supervisor(TS, None, flat_envelope(), 150.0)
    sup.late(1000)
    exc = feed(sup, ring)
    assert exc is not None and exc.rule == "unstable" and exc.tick == 1000 + HOLD


MAX_HOLD = int(np.ceil(sv.LATE_HOLD_MAX_WINDOWS * 0.5e-3 / TS))


def _ring(at: int, tau_s: float) -> np.ndarray:
    """A lightly damped mode kicked at tick ``at``: 3 V at 6 kHz decaying with ``tau_s``."""
    t = (np.arange(N_SYN) - at) * TS
    return np.where(t >= 0, 3.0 * np.exp(-np.clip(t, 0, None) / tau_s) * np.sin(2 * np.pi * 6000 * t), 0.0)


def test_a_kick_still_ringing_at_the_holds_end_is_held_while_it_falls(monkeypatch):
    """A mode ringing down with a 1.5 ms time constant is still beyond the band's bound (0.31 V RMS)
    when the 2 ms hold ends (0.56 V): its falling mean square extends the hold a window at a time,
    and once it is under the bound nothing fires. Without the extension it is stopped right at the
    hold's end; one that falls too slowly (20 ms) is stopped by the end of the longest hold."""
    sup = sv.Supervisor(TS, None, flat_envelope(), 150.0)
    sup.late(1000)
    assert feed(sup, _ring(1000, 1.5e-3)) is None
    monkeypatch.setattr(sv, "LATE_HOLD_MAX_WINDOWS", sv.LATE_HOLD_WINDOWS)  # no extension
    sup = sv.Supervisor(TS, None, flat_envelope(), 150.0)
    sup.late(1000)
    exc = feed(sup, _ring(1000, 1.5e-3))
    assert exc is not None and exc.tick == 1000 + HOLD
    monkeypatch.undo()
    sup = sv.Supervisor(TS, None, flat_envelope(), 150.0)
    sup.late(1000)
    exc = feed(sup, _ring(1000, 20e-3))
    assert exc is not None and exc.rule == "unstable" and 1000 + HOLD < exc.tick <= 1000 + MAX_HOLD, exc.tick


def test_the_safety_rules_never_hold():
    w = np.zeros((N_SYN, 2))
    w[1200:, 0] = 50e-6
    sup = sv.Supervisor(TS, (50e-6, 50e-6), flat_envelope(), 150.0)
    sup.late(1000)
    exc = feed(sup, np.zeros(N_SYN), w=w)
    assert exc is not None and exc.rule == "over-range" and exc.tick == 1200
    clamped = np.zeros(N_SYN, bool)
    clamped[1000:] = True
    big = flat_envelope(band_v=1e3, peak_v=1e3)
    sup = sv.Supervisor(TS, None, big, 150.0)
    sup.late(1000)
    exc = feed(sup, np.zeros(N_SYN), clamped=clamped)
    assert exc is not None and "sat at the" in str(exc) and exc.tick < 1000 + HOLD


def test_the_compiled_real_time_tick_tells_the_supervisor_of_a_late_tick(test_model):
    """Periods of 0.1 µs (every tick late, policy continue): after the run the supervisor holds
    until the last tick plus the hold, set by the compiled tick itself."""
    Ts, n = 1e-7, 50
    u = np.zeros((n, 2))
    sup = sv.Supervisor(Ts, None, flat_envelope(n=n), 150.0)
    lp = ControlLoop(SimDriver(test_model, Ts, 150.0, sensor=SensorSettings()), Ts, u, u, False,
                     ControllerSettings(), LoopSettings(clock="realtime", overrun_policy="continue",
                                                        ramp_s=2 * Ts), supervisor=sup)
    lp.arm()
    out = lp.run()
    assert lp._compiled is not None and out.reason == "done" and out.overruns >= n - 1
    assert sup.hold == (n - 1) + sup.par[12]
