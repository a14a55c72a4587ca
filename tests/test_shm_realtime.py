"""The compiled real-time tick through the plant process over the shared-memory link.

In real time over shm the loop's ticks run in one compiled call (:func:`run_ticks_shm_rt`): each
deadline sits just after one of the plant's sample edges, and each tick reads the sample of that
edge. Shown here: the read takes the sample of its edge, or a newer one, else leaves the newest
(its age decides), on a segment written by the test; with a real plant process on 127.0.0.1, the
compiled path is the one used, its first deadline is on the plant's clock, a plant stopped for a
while and resumed leaves every tick closing on its own sample (the segment's sample ring), and a
plant killed mid-run faults the run with the plant's own reason, the last command 0 V. No
wall-clock time is asserted.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import replace

import numpy as np
import pytest
import yaml
from test_sil import CONFIGS, write_job, write_scanner

from drivers.zenoh_embedded import _keep_off
from plant_sim.sil.shm import RING_SLOTS, SEGMENT_BYTES, C, H, M, R
from scanctl.config.job import load_job
from scanctl.config.scanner import load_scanner
from scanctl.runtime import kernel_shm
from scanctl.runtime.backends import zenoh_driver
from scanctl.runtime.loop import sample_lag
from scanctl.runtime.run import run_job, setup

RATE_HZ = 2000.0  # slow enough for the plant's Python fallback, and for a loaded machine's stalls


def _slow_job(tmp_path, lines: int, mode: str):
    """The paper's raster slowed down 10× (25 Hz lines, 5 ms transitions) at 2 kHz: the tube moves
    ≈ 0.5 µm on y between two samples, far above the sensor noise (2 nm)."""
    p = write_job(tmp_path, lines)
    raw = yaml.safe_load(p.read_text())
    raw["scan"].update(fast_axis_hz=25.0, transition_s=5e-3)
    raw["control"].update(rate_hz=RATE_HZ, mode=mode)
    p.write_text(yaml.safe_dump(raw))
    return p


def _run_rt(tmp_path, name: str, job, on_loop=None):
    sc = write_scanner(tmp_path, name=name, link="shm", reply_timeout_s=5.0)
    s = load_scanner(sc)
    # an age bound above a loaded machine's scheduler stalls (1-12 ms), and late ticks allowed:
    # what is tested is which sample a tick uses, not whether this machine keeps the rate
    s = replace(s, loop=replace(s.loop, clock="realtime", overrun_policy="continue", max_sample_age_s=0.25))
    got: dict = {}

    def factory(s_, Ts):
        got["driver"] = d = zenoh_driver(s_, Ts)
        opened = d.open

        def open_() -> None:  # the rate this loaded machine's round trip allows is not at issue
            opened()          # (the loop refuses a faster one before any voltage)
            d.min_period_s = None
        d.open = open_
        return d

    def hook(loop) -> None:
        got["loop"] = loop
        if on_loop is not None:
            on_loop(loop, got["driver"])

    m = run_job(setup(load_job(job), s), factory, results_dir=tmp_path / name, on_loop=hook)
    return m, got["driver"], got["loop"], sc


def _mailbox(a, f, tick: int, w: tuple[float, float], t_sample: float, code: int = 0) -> None:
    """Publish one measurement as the plant does (seqlock: odd while writing)."""
    s = int(a[M.SEQ])
    a[M.SEQ] = s + 1
    a[M.TICK], f[M.WX], f[M.WY], a[M.CODE], f[M.T_SAMPLE] = tick, w[0], w[1], code, t_sample
    a[M.SEQ] = s + 2


def _ring(a, f, tick: int, w: tuple[float, float], t_sample: float, epoch: int = 0) -> None:
    """Put one sample into its slot of the sample ring, as the realtime plant does."""
    b = R.BASE + (tick % RING_SLOTS) * 8
    s = int(a[b + R.SEQ])
    a[b + R.SEQ] = s + 1
    a[b + R.EPOCH], a[b + R.TICK], f[b + R.WX], f[b + R.WY], f[b + R.T_SAMPLE] = epoch, tick, *w, t_sample
    a[b + R.SEQ] = s + 2


def test_a_tick_takes_the_sample_of_its_edge_or_a_newer_one_and_else_the_newest_there_is():
    """:func:`kernel_shm._sample`, the read of the compiled real-time tick, on a segment written
    here: it takes the sample of the tick it wants (or a newer one); when that is not there by its
    give-up time it leaves the newest it has (whose age the tick then checks); an error reply and
    the plant's watchdog are told apart from a sample."""
    a = np.zeros(SEGMENT_BYTES // 8, np.int64)
    f = a.view(np.float64)
    ts, rs = np.zeros(4, np.int64), np.zeros(3)
    have = np.array([0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0])
    far = time.perf_counter() + 60.0
    _mailbox(a, f, 5, (1e-6, 2e-6), 0.5)
    seq, got = kernel_shm._sample(a, f, 0, 5, far, ts, have, 0, 0, rs)
    assert (seq, got) == (2, kernel_shm.GO)
    assert have.tolist() == [1e-6, 2e-6, 5.0, 0.5, 0.0, 1e-6, 2e-6, 5.0, 0.5]
    _mailbox(a, f, 7, (3e-6, 4e-6), 0.7)  # a newer one than wanted, not in the ring: taken
    seq, got = kernel_shm._sample(a, f, seq, 6, far, ts, have, 0, 0, rs)
    assert (seq, got) == (4, kernel_shm.GO) and have[2] == have[7] == 7.0 and have[0] == have[5] == 3e-6
    seq2, got = kernel_shm._sample(a, f, seq, 8, 0.0, ts, have, 0, 0, rs)  # not there, given up: the newest
    assert (seq2, got) == (seq, kernel_shm.GO) and have[2] == have[7] == 7.0
    a[M.SEQ] += 1  # a sample being written (odd seq) is never taken
    seq2, got = kernel_shm._sample(a, f, seq, 8, 0.0, ts, have, 0, 0, rs)
    assert have[2] == 7.0 and seq2 == seq
    a[M.SEQ] -= 1
    _mailbox(a, f, 8, (np.nan, np.nan), 0.0, code=5)
    seq, got = kernel_shm._sample(a, f, seq, 8, far, ts, have, 0, 0, rs)
    assert got == kernel_shm.REFUSED and have[4] == 5 and have[2] == 7.0
    a[H.WATCHDOG] = 1
    seq, got = kernel_shm._sample(a, f, seq, 9, far, ts, have, 0, 0, rs)
    assert got == kernel_shm.WATCHDOG


def test_a_tick_behind_the_plant_closes_on_its_own_edges_sample_from_the_ring():
    """The plant published ticks 10-13 at once (it was preempted): the ticks wanting 10, 11, 12
    each take their own sample from the ring, while the newest (13) is what the age is checked on;
    a slot of another epoch, or overwritten by a tick a ring later, or being written, is not taken
    (the newest is used, as without a ring)."""
    a = np.zeros(SEGMENT_BYTES // 8, np.int64)
    f = a.view(np.float64)
    ts, rs = np.zeros(4, np.int64), np.zeros(3)
    have = np.array([0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0])
    far = time.perf_counter() + 60.0
    for k in range(10, 14):
        _ring(a, f, k, (k * 1e-9, -k * 1e-9), k * 1e-5, epoch=3)
    _mailbox(a, f, 13, (13e-9, -13e-9), 13e-5)
    seq = 0
    for k in (10, 11, 12):
        seq, got = kernel_shm._sample(a, f, seq, k, far, ts, have, 0, 3, rs)
        assert got == kernel_shm.GO
        assert have[5:].tolist() == [k * 1e-9, -k * 1e-9, k, k * 1e-5]  # its own
        assert have[2:4].tolist() == [13.0, 13e-5]  # the newest: the age
    seq, got = kernel_shm._sample(a, f, seq, 10, far, ts, have, 0, 4, rs)  # another epoch's slot
    assert have[7] == 13.0
    _ring(a, f, 11 + RING_SLOTS, (1.0, 1.0), 1.0, epoch=3)  # 11's slot overwritten a ring later
    seq, got = kernel_shm._sample(a, f, seq, 11, far, ts, have, 0, 3, rs)
    assert have[7] == 13.0 and have[5] == 13e-9
    b = R.BASE + (12 % RING_SLOTS) * 8
    a[b + R.SEQ] += 1  # 12's slot being written
    seq, got = kernel_shm._sample(a, f, seq, 12, far, ts, have, 0, 3, rs)
    assert have[7] == 13.0
    a[b + R.SEQ] += 1
    seq, got = kernel_shm._sample(a, f, seq, 12, far, ts, have, 0, 3, rs)
    assert have[7] == 12.0  # written again: its own


def test_a_realtime_run_over_shm_is_compiled_and_its_clock_is_the_plants(tmp_path, model_cache):
    """A realtime 2DOF job over shm: the compiled real-time path ran it, tick 0's deadline is
    ``lag`` after one of the plant's sample edges, and every tick's lateness is recorded."""
    job = _slow_job(tmp_path, 4, "2dof")
    m, d, loop, sc = _run_rt(tmp_path, "rt", job)
    assert m["reason"] == "done", m["error"]
    k = loop._compiled
    assert isinstance(k, kernel_shm.Compiled) and k.realtime
    Ts = 1.0 / RATE_HZ
    phase = (loop._t0 - d.sample_clock_t0_s - sample_lag(d, Ts)) / Ts  # to float rounding of the times
    assert abs(phase - round(phase)) < 1e-6, phase
    n = m["ticks"]
    assert n == m["ticks_planned"]
    with np.load(tmp_path / "rt" / "run.npz") as z:
        late = z["lateness"][:n]
    assert np.all(late >= 0.0) and np.count_nonzero(late) > n // 2  # each tick measured its own
    assert m["overruns"] == int(np.count_nonzero(late > Ts))


def _at_tick(n0: int, act):
    """An ``on_loop`` hook of :func:`_run_rt`: once the loop is past tick ``n0``, ``act(the plant
    process's pid, the tick reached)`` on a thread of its own."""
    def hook(loop, d) -> None:
        def later() -> None:
            while loop.rec is None or loop.rec.n < n0:
                time.sleep(0.005)
            act(d.launcher.proc.pid, loop.rec.n)
        threading.Thread(target=later, daemon=True).start()
    return hook


def test_a_plant_killed_mid_run_faults_the_realtime_run_with_its_reason(tmp_path, model_cache):
    """SIGKILL to the plant process once the loop is past tick 200: the compiled ticks find no
    sample newer than the age bound, the driver knows the process exited, and the run faults with
    that (not "stale"), ramped; the last command in the mailbox is 0 V."""
    job = _slow_job(tmp_path, 40, "2dof")
    killed: list = []

    def kill(pid: int, n: int) -> None:
        killed.append(n)
        os.kill(pid, signal.SIGKILL)

    m, d, loop, _ = _run_rt(tmp_path, "kill", job, _at_tick(200, kill))
    assert killed
    assert m["state"] == "faulted", m
    assert "exited" in m["error"] or "liveliness" in m["error"], m["error"]
    assert killed[0] <= m["ticks"] < m["ticks_planned"]
    k = loop._compiled
    assert isinstance(k, kernel_shm.Compiled) and k.realtime
    assert d.last_command == (0.0, 0.0)
    assert (k.f[C.UX], k.f[C.UY]) == (0.0, 0.0)


STALL_S = 0.04  # 80 periods at 2 kHz: fewer than the ring's slots, well under the age bound (0.25 s)


def test_after_a_plant_stall_each_tick_closes_on_its_own_sample_from_the_ring(tmp_path, model_cache):
    """SIGSTOP to the plant process for 40 ms once the loop is past tick 200, then SIGCONT: the
    plant wakes, integrates the 80 boundaries it missed with the command it held, and publishes
    all their samples at once (the ring); the loop, which waited, catches up on them. Every tick
    then closed on a sample of its own: no two ticks in a row read the same one (the tube moves
    ≈ 0.5 µm on y between two samples, the ADC's step is 0.2 nm). Reading the newest sample, as
    before the ring, the ticks catching up would each take the one sample there was."""
    job = _slow_job(tmp_path, 40, "2dof")
    stalled: list = []

    def stall(pid: int, n: int) -> None:
        os.kill(pid, signal.SIGSTOP)
        try:
            stalled.append(n)
            time.sleep(STALL_S)
        finally:
            os.kill(pid, signal.SIGCONT)

    m, d, loop, _ = _run_rt(tmp_path, "stall", job, _at_tick(200, stall))
    assert stalled and m["reason"] == "done", m["error"]
    n = m["ticks"]
    with np.load(tmp_path / "stall" / "run.npz") as z:
        w, late = z["w"][:n], z["lateness"][:n]
    Ts = 1.0 / RATE_HZ
    # the stall held a tick up (it waited for its sample), and the ticks after it caught up, late
    # (a loaded machine may add stalls of its own: no more is asserted of the lateness)
    assert np.count_nonzero(late[stalled[0]:] > 10 * Ts) >= 0.5 * STALL_S / Ts
    same = np.flatnonzero(np.all(w[1:] == w[:-1], axis=1))
    assert same.size == 0, f"ticks {same[:10]} read their predecessor's sample"


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity") or len(os.sched_getaffinity(0)) < 2,
                    reason="needs two cores and Linux affinity")
def test_the_embedded_plant_is_kept_off_the_loops_core():
    """``loop.cpu`` set: the embedded plant process is placed on the other cores (its spinning thread
    would otherwise share the loop's core); with one core left to it, it gets exactly that."""
    cpu = min(os.sched_getaffinity(0))
    p = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        _keep_off(p.pid, cpu)
        assert os.sched_getaffinity(p.pid) == os.sched_getaffinity(0) - {cpu}
    finally:
        p.kill()
        p.wait()


def test_the_plants_fifo_priority_is_a_checked_flag_and_the_embedded_plant_gets_the_loops():
    """``plant-sim serve --fifo-priority``: 1-99 or a clear error naming the flag; the embedded
    plant of a realtime loop with ``loop.fifo_priority`` gets it on three or more cores only (two
    SCHED_FIFO spinners on two cores leave none to anything else)."""
    import argparse

    from plant_sim.schema import ConfigError
    from plant_sim.sil.serve_cmd import add_arguments, options_from
    from scanctl.runtime import backends
    from scanctl.runtime.backends import backend_settings, embedded_args

    p = argparse.ArgumentParser()
    add_arguments(p)
    base = ["--model", "m.npz", "--listen", "tcp/127.0.0.1:7447", "--clock", "realtime"]
    assert options_from(p.parse_args(base + ["--fifo-priority", "80"]))[1].fifo_priority == 80
    assert options_from(p.parse_args(base))[1].fifo_priority is None
    with pytest.raises(ConfigError) as e:
        options_from(p.parse_args(base + ["--fifo-priority", "0"]))
    assert e.value.field == "--fifo-priority"

    s = setup(load_job(CONFIGS / "jobs" / "paper-raster.yaml"), load_scanner(CONFIGS / "scanner-sil.yaml"))
    s = replace(s, loop=replace(s.loop, clock="realtime", fifo_priority=70))
    b = backend_settings(s)
    for cores, given in ((2, False), (3, True), (8, True)):
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(backends, "_cores", lambda c=cores: c)
            args = embedded_args(s, b, 2e-5)
        assert (args[args.index("--fifo-priority") + 1] == "70") if given else "--fifo-priority" not in args
