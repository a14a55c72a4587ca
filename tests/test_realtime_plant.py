"""The honest realtime plant: each command acts from its arrival, for as long as it was held.

The plant's time line (:class:`plant_sim.sil.server.PlantCore` in realtime, no Zenoh: arrivals
and wake-ups given explicit ``perf_counter`` times) is checked against the exact continuous-time
answer built from the physics: a damped mode driven by a voltage step ``u`` from ``t_a`` answers
``x(t) = (b u / w^2) [1 - e^{-z w s} (cos(w_d s) + z / sqrt(1 - z^2) sin(w_d s))]``, ``s = t - t_a``,
and the sensor reads ``w = sum_k c_k x_k + D u`` (residual compliance: instantaneous). Steps
superpose (the modes are linear), so a command sequence is a sum of such steps.
"""

from __future__ import annotations

import numpy as np
import pytest

from plant_sim.modal import ModalModel
from plant_sim.sil.server import PlantCore, ServeOptions

TS = 2e-5  # 50 kHz
F_HZ = (3000.0, 11000.0)  # two modes fast enough that a period-early command shows plainly
ZETA = (0.02, 0.05)


def two_mode_model() -> ModalModel:
    w = 2 * np.pi * np.array(F_HZ)
    # static gains c_k b_k / w_k^2 of ~100 nm/V (mode 1) and ~80 nm/V (mode 2), as a tube's
    b = np.array([[6.0, 0.0], [20.0, 15.0]])  # (n, 2): modal gains of u_x, u_y
    c = np.array([[6.0, 20.0], [0.0, 25.0]])  # (2, n)
    d = np.array([[2.0e-9, 0.0], [0.0, 1.0e-9]])  # m/V: the residual compliance
    return ModalModel(w, b, c, np.array(ZETA), ("x", "xy"), d_static=d)


def step_response(model: ModalModel, s: float) -> np.ndarray:
    """(2, 2) output at ``s`` after a unit step of each input from rest (exact, continuous time)."""
    if s <= 0:
        return np.zeros((2, 2))
    w, z = model.omega_rad_s, model.zeta
    wd = w * np.sqrt(1 - z**2)
    g = 1 - np.exp(-z * w * s) * (np.cos(wd * s) + z / np.sqrt(1 - z**2) * np.sin(wd * s))
    return model.c @ ((g / w**2)[:, None] * model.b) + model.d_static


def exact(model: ModalModel, steps: list[tuple[float, tuple[float, float]]], t: float) -> np.ndarray:
    """Output at ``t`` for a held input changing to ``u`` at each ``(t_a, u)`` (from 0 V at rest);
    times since tick 0."""
    out = np.zeros(2)
    prev = np.zeros(2)
    for t_a, u in steps:
        out += step_response(model, t - t_a) @ (np.asarray(u) - prev)
        prev = np.asarray(u, float)
    return out


def since_t0(core: PlantCore, at: float) -> tuple[float, float]:
    """``(perf_counter time, time since t0 as the plant sees it)`` of ``at`` periods after tick 0:
    the absolute time is rounded to perf_counter's ulp (~2e-12 s after hours of uptime), the plant
    works from the difference, and so does the exact answer."""
    t = core.t0 + at * TS
    return t, t - core.t0


@pytest.fixture
def core():
    c = PlantCore(two_mode_model(), ServeOptions(clock="realtime", Ts=TS, watchdog_s=10.0))
    c.reset(ticks=100)
    return c


def sample_at(core: PlantCore, tick: int) -> np.ndarray:
    """Wake the plant just after boundary ``tick`` and take the sample it publishes."""
    with core.lock:
        _, got = core.poll(core.t0 + tick * TS + 1e-3 * TS)
    assert got is not None and got[0] == tick
    assert got[3] == core.t0 + tick * TS  # stamped with its own boundary, not the wake-up
    return np.array(got[1:3])


def test_a_command_arriving_mid_period_acts_from_its_arrival(core):
    """10 V on x arriving half way through tick 2's period: exact to rounding at ticks 3..8;
    the plant of old (the command counted from the start of its period) is far off."""
    model = core.model
    t_a, r_a = since_t0(core, 2.5)
    code, *_ = core.accept(core.epoch, 2, 10.0, 0.0, now=t_a)
    assert code == 0
    worst = 0.0
    for k in range(3, 9):
        got = sample_at(core, k)
        want = exact(model, [(r_a, (10.0, 0.0))], k * TS)
        early = exact(model, [(2.0 * TS, (10.0, 0.0))], k * TS)  # what a period-early plant gives
        # rounding only: closed-form exact ZOH per interval (plant_sim.exact_zoh), ~1e-15 relative each
        assert np.abs(got - want).max() <= 1e-9 * np.abs(want).max()
        worst = max(worst, np.abs(early - want).max() / np.abs(want).max())
    assert worst > 0.05  # the test tells the two apart by far more than its tolerance


def test_superseded_commands_each_act_for_as_long_as_they_were_held(core):
    """Three commands within one period (the last two in the same period): each one counts for
    its own interval; none is lost, none counts from the wrong time."""
    model = core.model
    seq = [(1.25, 1, (5.0, -3.0)), (3.25, 3, (-8.0, 2.0)), (3.75, 4, (2.0, 6.0))]
    for at, tick, u in seq:
        assert core.accept(core.epoch, tick, *u, now=since_t0(core, at)[0])[0] == 0
    steps = [(since_t0(core, at)[1], u) for at, _, u in seq]
    for k in (4, 5, 7, 10):
        want = exact(model, steps, k * TS)
        assert np.abs(sample_at(core, k) - want).max() <= 1e-9 * np.abs(want).max()
    only_last = exact(model, [(3.0 * TS, (2.0, 6.0))], 4 * TS)  # the newest at the wake, from its period
    assert np.abs(only_last - exact(model, steps, 4 * TS)).max() > 0.05 * np.abs(only_last).max()


def test_an_arrival_at_any_time_acts_from_exactly_then(core):
    """Arrivals at arbitrary fractions of a period (not on any grid): exact to rounding."""
    model = core.model
    steps = [(1.0 + 0.3137, 1, (7.0, -2.0)), (2.0 + 0.0011, 2, (-4.0, 3.5)), (2.0 + 0.9973, 3, (1.5, 0.0))]
    for at, tick, u in steps:
        core.accept(core.epoch, tick, *u, now=since_t0(core, at)[0])
    for k in (3, 4, 9):
        want = exact(model, [(since_t0(core, at)[1], u) for at, _, u in steps], k * TS)
        assert np.abs(sample_at(core, k) - want).max() <= 1e-9 * np.abs(want).max()


def test_the_plant_reports_its_own_lateness_and_overruns(core):
    """A wake-up 3.5 periods after tick 1's boundary publishes tick 4's sample, 0.5 periods late,
    and counts ticks 2 and 3 as overruns (published never); the status carries it."""
    sample_at(core, 1)
    with core.lock:
        _, got = core.poll(core.t0 + 4.5 * TS)
    assert got[0] == 4
    t = core.status()["timing"]
    assert t["samples"] == 2 and t["overruns"] == 2
    # lateness is taken on the real clock at publication (the test's times are in the past)
    assert t["lateness_us"]["max"] > 0 and t["late"] >= 0
    assert core.status()["overruns"] == 2


def test_the_watchdog_zeroes_the_held_command_from_when_it_fires():
    """No command for watchdog_s: the plant holds 0 V from then on (and says so once)."""
    model = two_mode_model()
    core = PlantCore(model, ServeOptions(clock="realtime", Ts=TS, watchdog_s=1e-4))
    core.reset(ticks=100)
    core.accept(core.epoch, 0, 9.0, 0.0, now=core.t0 + 0.5 * TS)
    core.last_cmd_time -= 1.0  # the command came a second ago (monotonic clock)
    with core.lock:
        msg, _ = core.poll(core.t0 + 3 * TS)
    assert msg is not None and core.watchdog_tripped and core.held == (0.0, 0.0)
    assert core.line.held == (0.0, 0.0)
    with core.lock:
        msg2, _ = core.poll(core.t0 + 4 * TS)
    assert msg2 is None  # said once
