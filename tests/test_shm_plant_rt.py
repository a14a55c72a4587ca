"""The plant's compiled realtime loop over shared memory (:mod:`plant_sim.sil.shm_rt`).

The time line's arithmetic is compiled once (:func:`plant_sim.sil.hold.run_to`, :func:`latch`) and
shared by :class:`plant_sim.sil.hold.HonestHold` and the loop: checked here against the plant of
before (the same ZOH interval by interval in Python: to the bit) and the exact continuous-time
answer. The loop itself runs in a thread of this process against a real segment, a Python writer
on the driver's side: samples stamped with their boundary, commands latched as sent, refusals
answered through Python with the loop going on, the watchdog, the stop flag. No wall-clock bound
is asserted: the period is 1 ms and every wait is for an event, with a generous timeout.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from test_realtime_plant import TS, exact, since_t0, two_mode_model
from test_sil import wait_until

from plant_sim.chain import DacSettings, SensorSettings, quantiser
from plant_sim.exact_zoh import ExactModal
from plant_sim.modal import ModalModel
from plant_sim.sil import shm_rt
from plant_sim.sil.server import PlantCore, ServeOptions
from plant_sim.sil.shm import RING_SLOTS, C, H, M, R, create_segment
from plant_sim.sil.shm_serve import serve_shm
from plant_sim.sil.wire import Status


class ReferenceLine:
    """The time line as the plant integrated it before it was compiled (Python, one
    :meth:`ExactModal.advance` per interval, the DAC with ``round``): the reference, bit for bit."""

    def __init__(self, model, Ts, lsb):
        self.ex, self.Ts, self.lsb = ExactModal.from_model(model), Ts, lsb
        self.s = np.zeros(self.ex.n_states)
        self.t, self.tick, self.eff, self.bw = 0.0, 0, (0.0, 0.0), (0.0, 0.0)

    def run_to(self, t):
        nxt = (self.tick + 1) * self.Ts
        crossed = 0
        while t >= nxt:
            self.ex.advance(self.s, nxt - self.t, *self.eff)
            self.t, self.tick, crossed = nxt, self.tick + 1, crossed + 1
            nxt = (self.tick + 1) * self.Ts
        if crossed:
            self.bw = self.ex.output(self.s)
        if t > self.t:
            self.ex.advance(self.s, t - self.t, *self.eff)
            self.t = t

    def hold(self, ux, uy):
        q = self.lsb
        self.eff = (round(ux / q) * q, round(uy / q) * q) if q else (ux, uy)


SCRIPT = [(0.37, 0, (7.0, -2.0)), (1.0 + 0.0011, 1, (-4.0, 3.5)), (1.9973, 2, (1.5, 0.0)),
          (2.25, 3, (12.0, 8.0)), (2.5, 4, (-6.0, 1.0)), (5.0, 5, (3.0, -3.0)), (8.71, 6, (0.0, 9.0))]


@pytest.mark.parametrize("dac_bits", [0, 12])
def test_the_compiled_time_line_is_the_plant_of_before_to_the_bit_and_exact(dac_bits):
    """Arrivals at arbitrary fractions of a period (two within one, one on a boundary), wakes at
    boundaries and between them: every boundary's output equals the Python reference's bit for bit
    (same IEEE operations in the same order) and the exact continuous-time answer to rounding
    (1e-12 of the largest output: each interval's closed form is ~1e-15 relative, a few tens of
    intervals; without a DAC only: quantised commands are not the ones the exact answer holds)."""
    model = two_mode_model()
    opts = ServeOptions(clock="realtime", Ts=TS, watchdog_s=10.0, dac=DacSettings(bits=dac_bits))
    core = PlantCore(model, opts)
    core.reset(ticks=100)
    ref = ReferenceLine(model, TS, quantiser(dac_bits, core.limit_v))
    steps, i = [], 0
    for k in range(1, 13):
        while i < len(SCRIPT) and SCRIPT[i][0] < k + 0.5:
            at, tick, u = SCRIPT[i]
            t, r = since_t0(core, at)
            assert core.accept(core.epoch, tick, *u, now=t)[0] == 0
            ref.run_to(r)
            ref.hold(*u)
            steps.append((r, u))
            i += 1
        t, r = since_t0(core, k + 0.5)
        with core.lock:
            _, got = core.poll(t)
        ref.run_to(r)
        assert got[0] == k == ref.tick
        line = core.line
        assert (line._f[shm_rt.F_BW], line._f[shm_rt.F_BW + 1]) == ref.bw  # bits
        assert np.array_equal(line._s, ref.s) and line.t == ref.t
        if not dac_bits:
            want = exact(model, steps, k * TS)
            assert np.abs(np.array(ref.bw) - want).max() <= 1e-12 * np.abs(want).max()


def test_a_plant_reaching_several_boundaries_at_once_puts_each_ones_sample_in_the_ring():
    """A wake 5.4 periods after the last command (the plant was preempted): :func:`shm_rt._to`
    steps a boundary at a time and leaves the state bit for bit as one :func:`run_to` call does
    (the same intervals, in the same order), and every boundary reached has its own sample in its
    slot of the ring, stamped ``t0 + k Ts``: the Python time line's reading there, to the bit."""
    sensor = SensorSettings(noise_m=2e-9, adc_bits=18, adc_range_m=50e-6, seed=3)

    def made():
        opts = ServeOptions(clock="realtime", Ts=TS, watchdog_s=10.0, sensor=sensor, dac=DacSettings(bits=16))
        c = PlantCore(two_mode_model(), opts)
        c.reset(ticks=100)
        assert c.accept(c.epoch, 0, 7.0, -2.0, now=since_t0(c, 0.3)[0])[0] == 0
        return c

    cores = made(), made(), made()
    a, one, steps = cores
    rt = shm_rt.RtServe(a)
    rt.load(0)
    line = a.line
    shm_rt._to(rt.a, rt.f, rt.st, rt.fl, line._s, line._f, line._k, since_t0(a, 5.4)[1], line._ex,
               line._conv, a.chain.noise)
    one.line.run_to(since_t0(one, 5.4)[0])
    assert line._k[0] == one.line._k[0] == 5
    assert np.array_equal(line._s, one.line._s) and np.array_equal(line._f, one.line._f)
    for k in range(1, 6):
        steps.line.run_to(since_t0(steps, k + 0.01)[0])  # (at k itself, rounding may fall short)
        b = R.BASE + (k % RING_SLOTS) * 8
        assert rt.a[b + R.SEQ] == 2 and rt.a[b + R.TICK] == k and rt.a[b + R.EPOCH] == a.epoch
        assert (rt.f[b + R.WX], rt.f[b + R.WY]) == steps.line.sample()
        assert rt.f[b + R.T_SAMPLE] == a.t0 + k * TS


# ----- the loop in a thread, a Python writer on the driver's side ------------------------------------

RT_TS = 1e-3  # 1 kHz: robust on a loaded machine, the same code as at 50 kHz


class Writer:
    """The driver's end of the segment in Python: commands in (seqlock), measurements out."""

    def __init__(self, seg):
        self.seg, self.q, self.d = seg, seg.q, seg.d

    def command(self, epoch, tick, ux, uy):
        q, d = self.q, self.d
        s = q[C.SEQ]
        q[C.SEQ] = s + 1
        q[C.EPOCH], q[C.TICK] = epoch, tick
        d[C.UX], d[C.UY] = ux, uy
        q[C.SEQ] = s + 2

    def measurement(self):
        """``(seq, code, tick, wx, wy, t_sample)`` read whole."""
        q, d = self.q, self.d
        while True:
            s = q[M.SEQ]
            got = (s, q[M.CODE], q[M.TICK], d[M.WX], d[M.WY], d[M.T_SAMPLE])
            if not s & 1 and q[M.SEQ] == s:
                return got


@pytest.fixture
def served(request):
    """A realtime core (two modes, period 1 ms, watchdog 0.3 s, noise for 1000 ticks; or as the
    test's indirect parameter ``{"Ts": ..., "model": ..., "ticks": ...}`` says) reset onto a fresh
    segment and served by :func:`serve_shm` in a thread; yields ``(core, writer, stop, thread)``;
    ends the thread."""
    p = getattr(request, "param", {})
    sensor = SensorSettings(noise_m=2e-9, adc_bits=18, adc_range_m=50e-6, seed=3)  # as tests/test_sil.py's
    opts = ServeOptions(clock="realtime", Ts=p.get("Ts", RT_TS), watchdog_s=0.3, sensor=sensor,
                        dac=DacSettings(bits=16))
    core = PlantCore(p.get("model", two_mode_model()), opts)
    seg = create_segment()
    core.reset(ticks=p.get("ticks", 1000), shm=seg.name)
    assert core.link == "shm" and shm_rt.rt_eligible(core)
    stop = threading.Event()
    th = threading.Thread(target=serve_shm, args=(core, core.segment, stop), daemon=True)
    th.start()
    w = Writer(seg)
    try:
        wait_until(lambda: w.measurement()[0], 10.0)  # serving (a command before it starts is not seen)
        yield core, w, stop, th
    finally:
        stop.set()
        th.join(5.0)
        core._drop_segment()
        seg.close()


def _samples(w, n):
    """The next ``n`` distinct samples (code 0) as the driver would read them."""
    out, seen = [], w.measurement()[0]
    while len(out) < n:
        m = wait_until(lambda s=seen: (m := w.measurement())[0] != s and m, 5.0, poll=1e-4)
        seen = m[0]
        if m[1] == 0:
            out.append(m)
    return out


def test_the_compiled_loop_publishes_each_boundary_and_latches_what_was_sent(served):
    core, w, stop, th = served
    got = _samples(w, 4)
    ticks = [m[2] for m in got]
    assert all(b > a for a, b in zip(ticks, ticks[1:], strict=False))
    for _, _, k, *_, t_s in got:
        assert t_s == core.t0 + k * RT_TS  # its boundary's time, to the bit
    w.command(core.epoch, 1, 5.0, -3.0)
    wait_until(lambda: core.status()["commands"] == 1, 5.0)  # the status reads the loop live
    st = core.status()
    assert st["held_v"] == [5.0, -3.0] and core.rt_serve is not None and core.rt_serve.inside
    assert core.line.held == (5.0, -3.0)
    # a command from elsewhere (Zenoh) while the compiled loop owns the time line: refused, not raced
    assert core.accept(core.epoch, 50, 9.0, 9.0)[0] == Status.WRONG_EPOCH
    later = _samples(w, 3)  # and it goes on
    assert later[-1][2] > ticks[-1] and np.isfinite(later[-1][3])
    assert st["timing"]["samples"] >= 4
    stop.set()
    th.join(5.0)
    assert not th.is_alive()  # the stop flag ended the compiled call
    assert w.q[C.FAST] == 1  # the command was taken by the compiled loop, not by Python
    # the loop stopped at its last boundary: the sample it published is the Python chain's reading
    # there (the tick's noise, the ADC), to the bit
    _, code, k, wx, wy, _ = w.measurement()
    assert code == 0 and k == core.chain.tick == core.published and (wx, wy) == core.line.sample()
    assert core.status()["held_v"] == [5.0, -3.0] and core.commands == 1


# 20 Hz: the error reply stays in the mailbox a period (the next sample replaces it), time to see it
@pytest.mark.parametrize("served", [{"Ts": 0.05}], indirect=True)
@pytest.mark.parametrize("bad, code", [("epoch", Status.WRONG_EPOCH), ("range", Status.OUT_OF_RANGE),
                                       ("stale", Status.STALE_TICK), ("nan", Status.NON_FINITE)])
def test_a_refused_command_is_answered_through_python_and_the_loop_goes_on(served, bad, code):
    core, w, stop, th = served
    w.command(core.epoch, 5, 1.0, 1.0)
    wait_until(lambda: core.status()["commands"] == 1, 5.0)
    epoch, tick, ux = {"epoch": (core.epoch ^ 1, 6, 2.0), "range": (core.epoch, 6, 1e4),
                       "stale": (core.epoch, 4, 2.0), "nan": (core.epoch, 6, float("nan"))}[bad]
    w.command(epoch, tick, ux, 2.0)
    m = wait_until(lambda: (m := w.measurement())[1] and m, 5.0, poll=1e-4)
    assert m[1] == code and m[2] == tick and w.seg.read_text() in core.last_error
    assert core.errors == 1 and core.held == (1.0, 1.0)  # not applied
    w.command(core.epoch, 7, -2.0, 0.5)  # the loop took up again
    wait_until(lambda: core.status()["commands"] == 2, 5.0)
    assert core.status()["held_v"] == [-2.0, 0.5] and th.is_alive()
    stop.set()
    th.join(5.0)
    assert w.q[C.FAST] == 2  # both good commands taken by the compiled loop (the count, at its return)


def test_the_watchdog_trips_in_python_and_the_next_command_resumes(served):
    core, w, stop, th = served
    w.command(core.epoch, 1, 4.0, 2.0)
    wait_until(lambda: core.status()["commands"] == 1, 5.0)
    wait_until(lambda: w.q[H.WATCHDOG] == 1, 10.0)  # no command for 0.3 s
    assert core.watchdog_tripped and core.held == (0.0, 0.0) and core.line.held == (0.0, 0.0)
    assert "watchdog" in w.seg.read_text()
    n = core.status()["timing"]["samples"]
    wait_until(lambda: core.status()["timing"]["samples"] > n + 2, 5.0)  # still publishing
    w.command(core.epoch, 2, 3.0, 1.0)  # through Python (its "commands resumed"), then compiled again
    wait_until(lambda: not core.status()["watchdog_tripped"], 5.0)
    assert core.held == (3.0, 1.0) and w.q[H.WATCHDOG] == 1
    w.command(core.epoch, 3, 2.0, 1.0)
    wait_until(lambda: core.status()["commands"] == 3, 5.0)
    stop.set()
    th.join(5.0)
    assert w.q[C.FAST] == 2  # the first and the third


def slow_ringing_model() -> ModalModel:
    """Two lightly damped modes at 300 and 1100 Hz: their ringing lasts ~0.3 s, so when a command
    started to act within its 1 ms period still shows at the boundary a stop lands on."""
    w = 2 * np.pi * np.array([300.0, 1100.0])
    b = np.array([[6.0, 0.0], [20.0, 15.0]]) * 1e-2
    c = np.array([[6.0, 20.0], [0.0, 25.0]])
    return ModalModel(w, b, c, np.array([0.002, 0.005]), ("x", "xy"), d_static=np.diag([2.0e-9, 1.0e-9]))


@pytest.mark.parametrize("served", [{"model": slow_ringing_model()}], indirect=True)
def test_a_command_acts_from_when_the_compiled_loop_saw_it(served):
    """A command written mid-period: the loop integrates to the time it saw it, then latches it.
    The boundary output it stopped at equals the exact continuous-time answer for a step (the DAC's
    value) at that time — the time the core reports as the last command's (CLOCK_MONOTONIC, the
    clock of perf_counter) — to rounding; a command counted from the start of its period (the
    plant of old, or a latch before the integration) is far off."""
    core, w, stop, th = served
    Ts, model = core.chain.Ts, core.model
    _samples(w, 1)
    k0 = int((time.perf_counter() - core.t0) / Ts) + 1
    while time.perf_counter() < core.t0 + (k0 + 0.5) * Ts:  # aim at mid-period
        pass
    w.command(core.epoch, 1, 30.0, -20.0)
    wait_until(lambda: core.status()["commands"] == 1, 5.0)
    _samples(w, 2)  # boundaries after it
    stop.set()
    th.join(5.0)
    r_a = core.last_cmd_time - core.t0
    lsb = quantiser(16, core.limit_v)
    u = (float(np.rint(30.0 / lsb) * lsb), float(np.rint(-20.0 / lsb) * lsb))
    k = core.chain.tick
    got = core.line._f[shm_rt.F_BW:shm_rt.F_BW + 2]
    want = exact(model, [(r_a, u)], k * Ts)
    assert np.abs(got - want).max() <= 1e-9 * np.abs(want).max()  # rounding: a few intervals, ~1e-15 each
    frac = r_a / Ts % 1.0
    if 0.2 < frac < 0.8:  # it came near mid-period (a scheduler stall may move the writer)
        early = exact(model, [(np.floor(r_a / Ts) * Ts, u)], k * Ts)
        assert np.abs(early - want).max() > 0.01 * np.abs(want).max()


def test_the_compiled_loop_is_off_with_the_environment_switch_and_for_a_replaced_method(monkeypatch):
    """``SCANCTL_SHM_COMPILED=0`` (the baseline, a fallback), or a chain whose reading is not the
    shipped one: the Python realtime path serves (it calls what was replaced; the loop would not)."""
    core = PlantCore(two_mode_model(), ServeOptions(clock="realtime", Ts=RT_TS))
    core.reset(ticks=10)
    assert shm_rt.rt_eligible(core)
    monkeypatch.setenv("SCANCTL_SHM_COMPILED", "0")
    assert not shm_rt.rt_eligible(core)
    monkeypatch.delenv("SCANCTL_SHM_COMPILED")
    core.chain.sample = lambda: (0.0, 0.0)
    assert not shm_rt.rt_eligible(core)
    lockstep = PlantCore(two_mode_model(), ServeOptions(clock="lockstep", Ts=RT_TS))
    lockstep.reset(ticks=10)
    assert not shm_rt.rt_eligible(lockstep)


@pytest.mark.parametrize("served", [{"ticks": 4}], indirect=True)
def test_the_loop_goes_back_to_python_for_more_noise_and_goes_on(served):
    """Noise for 5 ticks drawn at reset: the loop returns before it runs out, Python draws more
    (as the Python path does), and the loop publishes on past it, each sample with its own tick's
    noise: the last one is the Python chain's reading at its boundary, to the bit."""
    core, w, stop, th = served
    wait_until(lambda: w.measurement()[2] > 10, 10.0, poll=1e-3)
    stop.set()
    th.join(5.0)
    assert core.chain.noise_ticks > 10
    _, code, k, wx, wy, _ = w.measurement()
    assert code == 0 and k == core.chain.tick > 10 and (wx, wy) == core.line.sample()
