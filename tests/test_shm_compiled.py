"""The compiled ends of the shared-memory link, with a real plant process on 127.0.0.1.

The atomic loads of :mod:`plant_sim.atomics` must re-read memory in a spin (a plain compiled load
is hoisted out of it: shown here too); a job over shm through the compiled tick on both sides
must give the in-process numbers to the last bit, and actually take the compiled paths (counted);
the rare cases must still reach the loop as the Python path raises them: an error reply of the
plant mid-run as :class:`DriverFault`, a killed plant as a fault with the last command 0 V.
"""

from __future__ import annotations

import os
import signal
import threading
import time

import numba
import numpy as np
import pytest
from test_shm_link import stopped
from test_sil import sim_reference, trajectories, wait_until, write_job, write_scanner

from drivers.base import DriverFault, DriverTimeout
from plant_sim.atomics import load_acquire, spin_until_changed, store_release
from plant_sim.sil.shm import C
from plant_sim.sil.shm_fast import CHUNK_COMMANDS
from scanctl.config.job import load_job
from scanctl.config.scanner import load_scanner
from scanctl.runtime import kernel_shm
from scanctl.runtime.backends import zenoh_driver
from scanctl.runtime.kernel import CHUNK
from scanctl.runtime.run import run_job, setup


@numba.njit(nogil=True)
def _plain_spin(a, i, old, max_passes):
    """:func:`spin_until_changed` with a plain load: the control that shows the hoisting."""
    k = 0
    while k < max_passes:
        if a[i] != old:
            return k
        k += 1
    return k


def _spin_against_a_writer(fn, max_passes: int) -> int:
    a = np.zeros(8, np.int64)
    fn(a, 3, 1, 10)  # compiled (or loaded) before the writer starts
    started = threading.Event()

    def writer() -> None:
        started.wait()
        time.sleep(0.02)  # the spinner is spinning by then (it started before the event was set)
        a[3] = 1

    t = threading.Thread(target=writer)
    t.start()
    try:
        started.set()
        return fn(a, 3, 0, max_passes)  # nogil: the writer runs while it spins
    finally:
        t.join()


def test_an_atomic_spin_sees_another_threads_store_and_a_plain_one_is_hoisted():
    """The acquire load re-reads the word every pass: the spin returns after the writer's store,
    having spun (> 0 passes: it started before), well before its pass budget (2^40 passes ≈ 5 min
    at 0.3 ns each). The same loop with a plain load returns its whole budget at once: LLVM
    hoisted the load, the spin never looked again (the failure the atomics prevent)."""
    # a try whose spinner only started after the store (a stall > 20 ms of a loaded machine) shows
    # nothing either way (0 passes): up to 5 tries, the first that shows counts
    tries = [_spin_against_a_writer(spin_until_changed, 1 << 40) for _ in range(5)]
    k = next((k for k in tries if k), 0)
    assert 0 < k < 1 << 40, tries
    plain = next(k for _ in range(5) if (k := _spin_against_a_writer(_plain_spin, 1 << 34)))
    assert plain == 1 << 34


def test_release_stores_and_acquire_loads_of_int_and_float_words():
    a = np.zeros(4, np.int64)
    f = a.view(np.float64)

    @numba.njit
    def roundtrip(a, f):
        store_release(a, 1, 7)
        store_release(f, 2, -2.5)
        return load_acquire(a, 1), load_acquire(f, 2)

    assert roundtrip(a, f) == (7, -2.5) and a[1] == 7 and f[2] == -2.5


def _run(tmp_path, name: str, lines: int, on_compiled=None, **backend):
    """A job over shm through an embedded plant; the loop's compiled exchange is handed to
    ``on_compiled`` (with the driver) before it runs. Returns the metrics, driver and exchange."""
    job = write_job(tmp_path, lines)
    sc = write_scanner(tmp_path, name=name, link="shm", **backend)
    got: dict = {}

    def factory(s, Ts):
        got["driver"] = zenoh_driver(s, Ts)
        return got["driver"]

    def on_loop(loop) -> None:
        got["k"] = loop._compiled
        if on_compiled is not None:
            on_compiled(loop._compiled, got["driver"])

    m = run_job(setup(load_job(job), load_scanner(sc)), factory, results_dir=tmp_path / name,
                on_loop=on_loop)
    return m, got["driver"], got["k"], job, sc


def test_the_compiled_exchange_equals_in_process_to_the_bit_and_is_the_one_used(tmp_path, model_cache,
                                                                               monkeypatch):
    """The paper raster (2DOF, the supervisor on; noise, ADC, DAC) cut to 45 lines over shm (more
    ticks than one compiled chunk of either end, 4096): the loop's compiled tick took every answer
    of the plant, the plant's compiled path answered every command, and the recording is the
    in-process one. The loop's spin budget is made long (2^36 passes, ≈ 20 s) so that no stall of
    a loaded machine sends an answer to the Python wait (with the shipped budget, ≈ 1 ms of
    yielding spin, a loaded machine's stalls do, and the count is the load's)."""
    monkeypatch.setattr(kernel_shm, "SPIN", 1 << 36)
    seen: dict = {}

    def plant_count(k, d) -> None:
        orig = d.close

        def close() -> None:  # after the ramp, before the segment goes
            sent = d.shm._cseq // 2  # the commands written (seq += 2 each)
            # the plant writes its count when its compiled spin returns (idle, after the last one)
            seen["plant_fast"] = wait_until(lambda: int(k.a[C.FAST]) == sent and sent, timeout=10.0)
            orig()
        d.close = close

    m, d, k, job, sc = _run(tmp_path, "cx", 45, plant_count, reply_timeout_s=5.0)
    assert m["reason"] == "done" and d.link == "shm"
    assert isinstance(k, kernel_shm.Compiled)
    ticks = m["ticks"]
    assert ticks > max(CHUNK, CHUNK_COMMANDS)  # past one chunk of each end
    assert (k.answers, k.waits) == (ticks, 0)  # every job tick's answer taken by compiled code
    assert seen["plant_fast"] > ticks  # the plant's compiled path answered every command (and the ramp's)
    z, s = trajectories(tmp_path / "cx"), sim_reference(job, sc, tmp_path / "sim")
    for key in ("t", "w", "u", "u_fb"):
        assert np.array_equal(z[key], s[key]), key


def test_with_the_compiled_ends_off_the_python_path_gives_the_same_bits(tmp_path, model_cache, monkeypatch):
    """``SCANCTL_SHM_COMPILED=0`` (the bench's baseline): no compiled exchange, the same recording."""
    monkeypatch.setenv("SCANCTL_SHM_COMPILED", "0")
    m, d, k, job, sc = _run(tmp_path, "py", 2, reply_timeout_s=5.0)
    assert m["reason"] == "done" and d.link == "shm" and k is None
    monkeypatch.delenv("SCANCTL_SHM_COMPILED")
    m2, _, k2, _, _ = _run(tmp_path, "cc", 2, reply_timeout_s=5.0)
    assert isinstance(k2, kernel_shm.Compiled) and k2.answers > 0
    z, c = trajectories(tmp_path / "py"), trajectories(tmp_path / "cc")
    assert np.array_equal(z["w"], c["w"]) and np.array_equal(z["u"], c["u"])


def _at_tick(k, tick: int, act, at: list) -> None:
    """Call ``act()`` once, between two compiled chunks, when the loop has reached ``tick`` (the tick
    it had reached goes into ``at``)."""
    orig = k.run

    def run(stop: int) -> int:
        if not at and int(k.io[0]) >= tick:
            at.append(int(k.io[0]))
            act()
        return orig(stop)
    k.run = run


def test_an_error_reply_mid_run_reaches_the_loop_as_a_driver_fault(tmp_path, model_cache, monkeypatch):
    """From tick ~300 on the loop's commands carry another epoch (as after a reset by another
    client): the plant's compiled path hands the first one to ``accept``, which refuses it; the
    loop's compiled spin hands the reply to the Python read, which raises the plant's reason at
    the next tick's read (that tick is recorded, none after it). The loop's spin budget is made
    long enough (2^36 passes, ≈ 20 s) that the compiled spin, not its budget running out, meets
    the reply: it must tell an error from a measurement itself."""
    monkeypatch.setattr(kernel_shm, "SPIN", 1 << 36)
    at: list = []

    def wrong_epoch(k, d) -> None:
        _at_tick(k, 300, lambda: k.io.__setitem__(6, (int(k.io[6]) + 1) & 0xFFFFFFFF), at)

    m, d, k, _, _ = _run(tmp_path, "ep", 4, wrong_epoch, reply_timeout_s=5.0)
    assert m["state"] == "faulted" and "WRONG_EPOCH" in m["error"], m["error"]
    assert f"refused the command of tick {at[0]} " in m["error"], (at, m["error"])
    assert m["ticks"] == at[0] + 1
    assert k.waits >= 1
    assert d.last_command == (0.0, 0.0)


def _kill(d, sig: signal.Signals) -> None:
    pid = d.launcher.proc.pid
    if sig == signal.SIGSTOP:
        # the timeout under test from here on (0.3 s: below the 1 s lease, so a frozen plant is the
        # timeout's to catch; a loaded machine may stall the start for longer)
        d.shm.timeout_s = 0.3
        os.kill(pid, sig)
        stopped(pid)  # the stop lands when the plant next enters the kernel: it may answer till then
    else:
        os.kill(pid, sig)
        d.launcher.proc.wait(10)


@pytest.mark.parametrize("sig, error, says", [
    (signal.SIGKILL, DriverFault, ("exited", "liveliness token")),
    (signal.SIGSTOP, DriverTimeout, ("no measurement of tick",)),
], ids=["kill", "stop"])
def test_a_killed_or_frozen_plant_faults_the_run_and_the_last_command_is_zero(tmp_path, model_cache, sig,
                                                                              error, says):
    """SIGKILL (SIGSTOP) to the plant process at tick ~300: the compiled spin gets no answer, the
    Python wait learns the plant is gone (its process exited, its token went) or silent past the
    reply timeout, the run faults with that error, and the zero command is the last in the mailbox."""
    at: list = []
    raised: list = []

    def kill(k, d) -> None:
        _at_tick(k, 300, lambda: _kill(d, sig), at)
        orig = k._wait

        def wait() -> None:  # the error the Python wait raised, as the loop got it
            try:
                orig()
            except Exception as exc:
                raised.append(exc)
                raise
        k._wait = wait
        close = d.close

        def cont_and_close() -> None:  # a stopped plant is let go on, so that the driver can end it
            if sig == signal.SIGSTOP:
                os.kill(d.launcher.proc.pid, signal.SIGCONT)
            close()
        d.close = cont_and_close

    m, d, k, _, _ = _run(tmp_path, "kl", 4, kill, reply_timeout_s=5.0)
    assert m["state"] == "faulted" and "plant 'tube0'" in m["error"], m["error"]
    assert any(w in m["error"] for w in says), m["error"]
    # the token's loss, if heard before the next chunk, stops it before a tick; else that chunk's
    # first command is recorded and never answered
    assert m["ticks"] in (at[0], at[0] + 1)
    if sig == signal.SIGSTOP or raised:  # a kill may be heard (the token) before the next wait
        assert isinstance(raised[0], error), raised
    assert d.last_command == (0.0, 0.0)
    assert (k.f[C.UX], k.f[C.UY]) == (0.0, 0.0)


def test_the_plant_fast_path_is_warm_and_steps_as_accept_does(test_model):
    """In process, no Zenoh: a plant core loads its compiled path when made (the one signature the
    real call runs: the first command over shm is not answered a compile late), and three commands
    through it give the measurements ``PlantCore.accept`` gives, to the bit."""
    from plant_sim.chain import DacSettings, SensorSettings
    from plant_sim.sil import shm_fast
    from plant_sim.sil.server import PlantCore, ServeOptions
    from plant_sim.sil.shm import M, create_segment

    opts = ServeOptions(sensor=SensorSettings(noise_m=2e-9, adc_bits=18, seed=7), dac=DacSettings(bits=16))
    core, ref = PlantCore(test_model, opts), PlantCore(test_model, opts)
    signatures = len(shm_fast.serve_fast.signatures)
    seg = create_segment()
    try:
        core.reset(ticks=10, shm=seg.name)
        ref.reset(ticks=10)
        ref.epoch = core.epoch  # the same epoch, so the same commands are in order for both
        fast = shm_fast.FastServe(core, core.segment)
        q, d = seg.q, seg.d
        last = 0
        for n, (ux, uy) in enumerate([(12.5, -3.0), (40.0, 7.25), (-149.0, 0.5)]):
            q[C.SEQ] = 2 * n + 1
            q[C.EPOCH], q[C.TICK], d[C.UX], d[C.UY] = core.epoch, n, ux, uy
            q[C.SEQ] = 2 * n + 2
            status, last = fast.serve(last)
            assert status == shm_fast.IDLE and last == 2 * n + 2
            code, _, t, wx, wy = ref.accept(core.epoch, n, ux, uy)
            assert code == 0 and (q[M.TICK], q[M.CODE]) == (t, 0) == (n + 1, 0)
            assert (d[M.WX], d[M.WY]) == (wx, wy)
        assert fast.served == 3 == core.commands and core.chain.tick == 3
        assert len(shm_fast.serve_fast.signatures) == signatures >= 1  # nothing compiled for the call
    finally:
        core._drop_segment()
        seg.close()


def test_the_compiled_clamp_is_the_drivers():
    """The compiled write clamps and counts as :meth:`Driver.write` does (no shipped raster over shm
    saturates: the planner refuses one that needs more than the amplifier gives)."""
    from drivers.base import Driver

    class Null(Driver):
        def _write(self, tick, ux, uy):
            pass

    lim = 150.0
    d = Null(lim)
    for u in (-1e9, -150.0000001, -150.0, -3.5, 0.0, -0.0, 149.99, 150.0, 150.0000001, 1e9):
        c0 = d.clamps
        sent, _ = d.write(0, u, 0.0)
        got, clamped = kernel_shm._clamp(u, lim)
        assert (got, clamped) == (sent, d.clamps - c0), u
        assert np.signbit(got) == np.signbit(sent)
