"""SIL with real processes on 127.0.0.1: plant process, Zenoh driver, ``scanctl run``.

Every process a test starts, the test ends (context managers with try/finally, SIGKILL on the
way out); every Zenoh session is peer mode with multicast scouting off, on free loopback ports
picked per test. The jobs are the paper raster cut to a few lines, with sensor noise and ADC/DAC
quantisation switched on so that "the same numbers" covers the whole plant chain.
"""

from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import yaml
from ports import PortTaken, closed_port, on_a_free_port, taken

from plant_sim.sil.session import open_session, session_config
from plant_sim.sil.wire import (
    MEASUREMENT,
    Status,
    decode_command,
    decode_reply,
    encode_command,
    encode_ctl,
    encode_measurement,
    plant_keys,
)
from scanctl.config.job import load_job
from scanctl.config.scanner import load_scanner
from scanctl.runtime.run import run_job, setup, sim_driver

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
PY = sys.executable
LEASE_S = 1.0  # transport/link/tx/lease of the plants here (the default lease_ms: 1000)
RAMP_TICKS = 100  # the loop's 2 ms ramp to zero at 50 kHz, after a job that ends normally


# -- helpers ----------------------------------------------------------------------------------

def wait_until(cond, timeout: float, poll: float = 0.01, swallow: tuple = ()):
    """Wait for ``cond()`` to be truthy (its value is returned), at most ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            v = cond()
        except swallow:
            v = None
        if v:
            return v
        if time.monotonic() > deadline:
            raise AssertionError(f"condition not met within {timeout:g} s")
        time.sleep(poll)


def write_job(tmp_path: Path, lines: int, name: str = "job") -> Path:
    job = yaml.safe_load((CONFIGS / "jobs" / "paper-raster.yaml").read_text())
    job["scan"]["lines"] = lines  # 2 lines: 1038 ticks at 50 kHz
    p = tmp_path / f"{name}.yaml"
    p.write_text(yaml.safe_dump(job))
    return p


def write_scanner(tmp_path: Path, name: str = "sc", plant: str = "tube-test.yaml", seed: int = 7,
                  controller: dict | None = None, **backend) -> Path:
    raw = {
        "scanner": {"name": name, "design_model": str(CONFIGS / "tube-nominal.yaml"),
                    "plant_model": str(CONFIGS / plant)},
        "amplifier": {"limit_v": 150.0, "slew_v_per_s": 2.0e6},
        "controller": controller or {},
        # noise well above one ADC LSB (100 µm / 2^18 = 0.38 nm), a 16-bit DAC over ±150 V
        "sensor": {"noise_m": 2.0e-9, "adc_bits": 18, "adc_range_m": 50.0e-6, "seed": seed},
        "dac": {"bits": 16, "amp_gain": 1.0},
        "backend": {"kind": "zenoh", **backend},
    }
    p = tmp_path / f"{name}.yaml"
    p.write_text(yaml.safe_dump(raw))
    return p


class Proc:
    """A child process whose stderr is read into lines by a thread (so it never blocks)."""

    def __init__(self, cmd: list[str]):
        self.cmd = cmd
        self.p = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                  stderr=subprocess.PIPE, text=True)
        self.lines: queue.SimpleQueue[str] = queue.SimpleQueue()
        self.err: list[str] = []
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self) -> None:
        for line in self.p.stderr:
            self.err.append(line)
            self.lines.put(line)

    @property
    def pid(self) -> int:
        return self.p.pid

    def wait_for(self, text: str, timeout: float) -> str:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=0.05)
            except queue.Empty:
                assert self.p.poll() is None, f"{self.cmd[2]} exited: {''.join(self.err)}"
                continue
            if text in line:
                return line
        raise AssertionError(f"no {text!r} on stderr within {timeout} s: {''.join(self.err)}")

    def finish(self, timeout: float) -> tuple[int, str]:
        """Wait for the exit; stdout and the return code."""
        out, _ = self.p.communicate(timeout=timeout)
        self._t.join(timeout=2)
        return self.p.returncode, out

    def kill(self) -> None:
        if self.p.poll() is None:
            self.p.kill()
        self.p.wait(timeout=10)


@contextmanager
def started(cmd: list[str]):
    p = Proc(cmd)
    try:
        yield p
    finally:
        p.kill()


@contextmanager
def plant(scanner: Path, name: str, *extra: str):
    """A plant process from a scanner config on a loopback port (tests/ports.py: a taken one is
    retried on another), until the block ends."""
    def start(port: int) -> tuple[Proc, str]:
        endpoint = f"tcp/127.0.0.1:{port}"
        p = Proc([PY, "-m", "plant_sim.sil.serve_cmd", "--scanner", str(scanner), "--name", name,
                  "--listen", endpoint, *extra])
        try:
            p.wait_for(": ready: ", timeout=60)
        except AssertionError:
            p.kill()
            if taken("".join(p.err)):
                raise PortTaken("".join(p.err)) from None
            raise
        return p, endpoint

    p, endpoint = on_a_free_port(start)
    try:
        yield p, endpoint
    finally:
        p.kill()


def scanctl_run(job: Path, scanner: Path, results: Path, *args: str) -> list[str]:
    return [PY, "-m", "scanctl.cli", "run", str(job), "--scanner", str(scanner), "--results", str(results),
            "--json", *args]


def run_cli(cmd: list[str], timeout: float = 120) -> dict:
    with started(cmd) as p:
        rc, out = p.finish(timeout)
    m = json.loads(out)
    assert rc == 0 and m["reason"] == "done", "".join(p.err)
    return m


def sim_reference(job: Path, scanner: Path, results: Path) -> dict:
    """The same job through the in-process plant (``--backend sim``), in this process."""
    run_job(setup(load_job(job), load_scanner(scanner)), sim_driver, results_dir=results)
    return trajectories(results)


def trajectories(results: Path) -> dict:
    with np.load(results / "run.npz") as z:
        return {k: z[k] for k in ("t", "w", "u", "u_fb")}


def assert_same(a: dict, b: dict) -> None:
    assert a["w"].shape == b["w"].shape
    assert np.abs(a["w"] - b["w"]).max() <= 1e-12  # the required bound (in fact bit-equal)
    assert np.abs(a["u"] - b["u"]).max() <= 1e-12
    assert np.array_equal(a["w"], b["w"]) and np.array_equal(a["u"], b["u"])  # to the last bit


@contextmanager
def raw_session(*, connect=(), listen=None):
    s = open_session(session_config(connect=list(connect), listen=listen, lease_ms=1000), "test")
    try:
        yield s
    finally:
        s.close()


def processes_with(arg: str) -> list[int]:
    """PIDs whose command line holds ``arg`` as one argument."""
    out = []
    for d in Path("/proc").iterdir():
        try:
            if d.name.isdigit() and arg.encode() in (d / "cmdline").read_bytes().split(b"\0"):
                out.append(int(d.name))
        except OSError:
            pass
    return out


# -- the required behaviour -------------------------------------------------------------------------

def test_zenoh_lockstep_equals_sim_and_the_embedded_plant_is_ended(tmp_path, model_cache):
    """Default backend (zenoh), no endpoint: scanctl starts its own plant, runs, ends it."""
    name = f"emb{os.getpid()}"
    job, sc = write_job(tmp_path, 2), write_scanner(tmp_path, reply_timeout_s=2.0, name=name)
    m = run_cli(scanctl_run(job, sc, tmp_path / "z"))
    assert m["ticks"] == m["ticks_planned"] == 1038
    z = trajectories(tmp_path / "z")
    s = sim_reference(job, sc, tmp_path / "s")
    assert_same(z, s)
    # the comparison covers noise and the ADC: readings are noisy multiples of one LSB
    lsb = 100e-6 / 2**18
    assert np.allclose(z["w"] / lsb, np.round(z["w"] / lsb), rtol=0, atol=1e-6)
    assert np.abs(np.diff(z["w"][:50, 1])).max() > 0  # at rest, only the noise moves it
    assert processes_with(name) == []  # the embedded plant is gone with the run


def test_zenoh_equals_sim_with_the_feedback_on(tmp_path, model_cache):
    """The shipped PI + velocity damping + notch closes the loop through the Zenoh plant: the
    same trajectories as in process, to the last bit (lockstep is deterministic)."""
    shipped = yaml.safe_load((CONFIGS / "scanner-sil.yaml").read_text())["controller"]
    name = f"fb{os.getpid()}"
    job = write_job(tmp_path, 2)
    sc = write_scanner(tmp_path, reply_timeout_s=2.0, name=name, controller=shipped)
    m = run_cli(scanctl_run(job, sc, tmp_path / "z"))
    assert m["ticks"] == 1038 and m["u_fb_rms_v"]["x"] > 0.1  # the feedback acts
    z = trajectories(tmp_path / "z")
    assert np.abs(z["u_fb"]).max() > 0.5
    assert_same(z, sim_reference(job, sc, tmp_path / "s"))


@pytest.mark.parametrize("sig, reply_timeout_s, bound_s, says", [
    # killed: the link closes, the token goes within ~20 ms; the required bound is 2 s to exit
    (signal.SIGKILL, 0.5, 2.0, "liveliness token"),
    # frozen, reply timeout longer than the lease: the lease (1 s) must catch it; issue: lease + 2 s
    (signal.SIGSTOP, 5.0, LEASE_S + 2.0, "liveliness token"),
    # frozen, default 0.5 s reply timeout: the timeout catches it first
    (signal.SIGSTOP, 0.5, LEASE_S + 2.0, "no measurement of tick"),
], ids=["kill", "stop-lease", "stop-timeout"])
def test_lost_plant_faults_the_job_and_the_last_command_is_zero(tmp_path, model_cache, sig, reply_timeout_s,
                                                                 bound_s, says):
    job = write_job(tmp_path, 96)  # ~10 500 ticks: several seconds at lockstep SIL speed
    sc = write_scanner(tmp_path, reply_timeout_s=reply_timeout_s, link="zenoh")  # the spy hears Zenoh
    spy_port = closed_port()  # nobody listens there yet: the spy session below does
    zcfg = tmp_path / "zenoh.json5"  # the driver connects to the spy as well as to the plant
    zcfg.write_text(json.dumps({"connect": {"endpoints": [f"tcp/127.0.0.1:{spy_port}"]}}))
    with plant(sc, "tube0") as (pl, endpoint), \
            raw_session(listen=[f"tcp/127.0.0.1:{spy_port}"]) as spy:
        sent: list = []

        def spied(sample) -> None:
            sent.append((time.monotonic(), decode_command(sample.payload.to_bytes())))

        sub = spy.declare_subscriber(plant_keys("tube0").cmd, spied)
        with started(scanctl_run(job, sc, tmp_path / "r", "--plant-endpoint", endpoint,
                                 "--zenoh-config", str(zcfg))) as run:
            run.wait_for("running:", timeout=60)
            os.kill(pl.pid, sig)
            t_sig = time.monotonic()
            rc, out = run.finish(timeout=30)
            took = time.monotonic() - t_sig
            print(f"{sig.name}: scanctl run exited {took:.3f} s after the signal")
        # the spy's last sample (the zero command) may still be in flight: wait for it
        wait_until(lambda: sent and sent[-1][1][2:] == (0.0, 0.0), timeout=2.0)
        sub.undeclare()
    m = json.loads(out)
    assert rc != 0 and m["state"] == "faulted", "".join(run.err)
    assert took <= bound_s, f"exited {took:.2f} s after {sig.name}"
    assert "plant 'tube0'" in m["error"] and says in m["error"], m["error"]
    assert 0 < m["ticks"] < m["ticks_planned"]
    # the fault path commanded zero, after the loss, at the tick the loop had reached
    t_last, (_, tick, ux, uy) = sent[-1]
    assert (ux, uy) == (0.0, 0.0) and t_last > t_sig and tick == m["ticks"]
    assert any(c[1][2] != 0.0 for c in sent[:-1])  # and it was running before


def ctl(session, key: str, op: str, **fields):
    replies = list(session.get(key, payload=encode_ctl(op, **fields), timeout=5.0))
    assert len(replies) == 1
    r = replies[0]
    if r.ok is not None:
        return True, json.loads(r.ok.payload.to_bytes())
    return False, json.loads(r.err.payload.to_bytes())


def test_bad_messages_get_error_replies_and_the_plant_then_serves_a_job(tmp_path, model_cache):
    job, sc = write_job(tmp_path, 2), write_scanner(tmp_path)
    keys = plant_keys("tube0")
    with plant(sc, "tube0") as (_pl, endpoint):
        with raw_session(connect=[endpoint]) as s:
            got: queue.SimpleQueue = queue.SimpleQueue()
            sub = s.declare_subscriber(keys.meas, lambda smp: got.put(decode_reply(smp.payload.to_bytes())))
            pub = s.declare_publisher(keys.cmd)

            def send(buf: bytes):
                pub.put(buf)
                return got.get(timeout=5.0)  # every message gets exactly one reply

            # the declarations reach the plant: probe with a refused message until it answers
            probes = wait_until(lambda: (pub.put(b"probe"), got.get(timeout=0.1))[1], timeout=5.0,
                                swallow=(queue.Empty,))
            assert probes.code == Status.BAD_LENGTH
            n_probes = 1
            while True:  # replies to probes still in flight
                try:
                    got.get(timeout=0.2)
                    n_probes += 1
                except queue.Empty:
                    break
            ok, rep = ctl(s, keys.ctl, "reset", Ts=2e-5, seed=7, ticks=10)
            ep = rep["epoch"]
            assert ok and rep["tick"] == 0
            good = [send(encode_command(ep, n, 20.0, -10.0)) for n in range(2)]
            assert [(r.code, r.tick) for r in good] == [(0, 1), (0, 2)]
            bad = {
                "short": (encode_command(ep, 2, 1.0, 1.0)[:31], Status.BAD_LENGTH),
                "long": (encode_command(ep, 2, 1.0, 1.0) + b"\0", Status.BAD_LENGTH),
                "empty": (b"", Status.BAD_LENGTH),
                "garbage": (bytes(range(200, 232)), Status.BAD_MAGIC),
                "not a command": (encode_measurement(ep, 2, 1.0, 1.0), Status.BAD_KIND),
                "nan": (encode_command(ep, 2, float("nan"), 1.0), Status.NON_FINITE),
                "inf": (encode_command(ep, 2, 1.0, float("-inf")), Status.NON_FINITE),
                "over range": (encode_command(ep, 2, 150.01, 0.0), Status.OUT_OF_RANGE),
                "far over range": (encode_command(ep, 2, 0.0, -1e9), Status.OUT_OF_RANGE),
                "duplicate": (encode_command(ep, 1, 1.0, 1.0), Status.DUPLICATE_TICK),
                "stale": (encode_command(ep, 0, 1.0, 1.0), Status.STALE_TICK),
                "skipped": (encode_command(ep, 7, 1.0, 1.0), Status.SKIPPED_TICK),
                "other epoch": (encode_command((ep + 1) % 2**32, 2, 1.0, 1.0), Status.WRONG_EPOCH),
            }
            for what, (buf, code) in bad.items():
                r = send(buf)
                assert r.code == code and r.text, (what, r)
            for payload, field in ((b"\xffnot json", "ctl"), (b'{"op": "explode"}', "ctl.op"),
                                   (b'{"op": "reset", "Ts": -1.0}', "ctl.Ts")):
                replies = list(s.get(keys.ctl, payload=payload, timeout=5.0))
                assert len(replies) == 1 and replies[0].err is not None
                assert json.loads(replies[0].err.payload.to_bytes())["field"] == field
            ok, st = ctl(s, keys.ctl, "status")
            assert ok and st["tick"] == 2 and st["commands"] == 2
            assert st["errors"] == len(bad) + 3 + n_probes
            assert st["epoch"] == ep  # a refused reset changed nothing either
            # state untouched: the next tick is what it would have been without the bad messages
            r = send(encode_command(ep, 2, 5.0, 5.0))
            assert r.code == 0 and r.tick == 3
            sub.undeclare()
            pub.undeclare()
        m = run_cli(scanctl_run(job, sc, tmp_path / "z", "--plant-endpoint", endpoint))
    assert_same(trajectories(tmp_path / "z"), sim_reference(job, sc, tmp_path / "s"))
    assert m["ticks"] == 1038


def test_a_plant_with_a_smaller_range_is_refused_before_any_voltage(tmp_path, model_cache):
    """A plant started with ``--limit-v 40`` (another amplifier, or the wrong plant) under a
    ±150 V scanner: the paper raster's 51 V would be refused by the plant mid-scan, so the
    driver refuses the plant when it opens, naming both ranges, and no command ever reaches it."""
    job, sc = write_job(tmp_path, 2), write_scanner(tmp_path)
    with plant(sc, "small", "--limit-v", "40") as (_pl, endpoint):
        with started(scanctl_run(job, sc, tmp_path / "z", "--plant-endpoint", endpoint,
                                 "--plant-name", "small")) as p:
            rc, out = p.finish(timeout=120)
        with raw_session(connect=[endpoint]) as s:
            ok, st = ctl(s, plant_keys("small").ctl, "status")
    m = json.loads(out)
    assert rc in (1, 2) and m["state"] == "faulted", (rc, "".join(p.err))
    assert "±40 V" in m["error"] and "±150 V" in m["error"], m
    assert ok and st["limit_v"] == 40.0 and st["commands"] == 0 and st["errors"] == 0, st
    assert "Traceback" not in "".join(p.err)


def test_two_plants_on_one_network_two_jobs_at_once_no_cross_talk(tmp_path, model_cache):
    """Plant B connects to plant A (one Zenoh network); both drivers connect to A only, so
    tubeB's traffic crosses the network. Different plants, seeds and hence trajectories."""
    job = write_job(tmp_path, 2)
    sa = write_scanner(tmp_path, "sa", plant="tube-test.yaml", seed=1)
    sb = write_scanner(tmp_path, "sb", plant="tube-nominal.yaml", seed=2)
    with plant(sa, "tubeA") as (_a, ep_a), plant(sb, "tubeB", "--connect", ep_a) as (_b, _ep_b):
        runs = [started(scanctl_run(job, sc, tmp_path / tag, "--plant-endpoint", ep_a, "--plant-name", name))
                for sc, tag, name in ((sa, "za", "tubeA"), (sb, "zb", "tubeB"))]
        with runs[0] as ra, runs[1] as rb:
            outs = [r.finish(timeout=120) for r in (ra, rb)]
        for (rc, out), r in zip(outs, (ra, rb), strict=True):
            assert rc == 0 and json.loads(out)["reason"] == "done", "".join(r.err)
        with raw_session(connect=[ep_a]) as s:
            counts = [ctl(s, plant_keys(n).ctl, "status")[1] for n in ("tubeA", "tubeB")]
    ticks = json.loads(outs[0][1])["ticks"]
    # each plant applied exactly its own job's commands: the job, then the ramp to zero
    assert [c["commands"] for c in counts] == [ticks + RAMP_TICKS] * 2
    assert [c["errors"] for c in counts] == [0, 0]
    za, zb = trajectories(tmp_path / "za"), trajectories(tmp_path / "zb")
    assert_same(za, sim_reference(job, sa, tmp_path / "sa_ref"))
    assert_same(zb, sim_reference(job, sb, tmp_path / "sb_ref"))
    assert np.abs(za["w"] - zb["w"]).max() > 1e-8  # the two jobs are told apart by their numbers


def test_realtime_plant_holds_the_command_and_its_watchdog_zeroes_it(tmp_path, test_model):
    """Realtime at 2 kHz: the plant holds the last command (DAC) and publishes every period;
    0.2 s after the commands stop it drives its outputs to zero and says so. (0.2 s rather than
    the default 0.1 s: a loaded 2-core machine can hold this test's sender back for tens of ms.)"""
    sc = write_scanner(tmp_path)
    keys = plant_keys("rt0")
    with plant(sc, "rt0", "--clock", "realtime", "--rate-hz", "2000", "--watchdog-s", "0.2") as (pl, ep):
        with raw_session(connect=[ep]) as s:
            got: queue.SimpleQueue = queue.SimpleQueue()
            seen: list = []

            def on_meas(smp) -> None:
                item = (time.monotonic(), smp.payload.to_bytes())
                seen.append(item)
                got.put(item)
            sub = s.declare_subscriber(keys.meas, on_meas)
            pub = s.declare_publisher(keys.cmd)
            ok, rep = ctl(s, keys.ctl, "reset", clock="realtime")
            assert ok and rep["status"]["clock"] == "realtime"
            ep_ = rep["epoch"]
            # the free-running plant's measurements reach us: our declarations are through
            wait_until(lambda: any(decode_reply(b).epoch == ep_ for _, b in seen), timeout=5.0)
            for n in range(40):  # ~20 ms of commands at 2 kHz, then silence
                time.sleep(0.0005)
                pub.put(encode_command(ep_, n, 30.0, 0.0))
            t_stop = time.monotonic()  # just after the last command went out
            # the watchdog's error reply, then 0.35 s of zeroed output after it
            wait_until(lambda: any(len(b) != MEASUREMENT.size for _, b in seen), timeout=5.0)
            t_wd0 = next(t for t, b in seen if len(b) != MEASUREMENT.size)
            wait_until(lambda: seen[-1][0] >= t_wd0 + 0.35, timeout=5.0)
            ok, st = ctl(s, keys.ctl, "status")
            sub.undeclare()
            pub.undeclare()
    msgs = []
    while not got.empty():
        msgs.append(got.get())
    meas = [(t, decode_reply(b)) for t, b in msgs if len(b) == MEASUREMENT.size]
    errors = [(t, decode_reply(b)) for t, b in msgs if len(b) != MEASUREMENT.size]
    # free-running: about one measurement per 0.5 ms period (at least half: a loaded 2-core box)
    span = meas[-1][0] - meas[0][0]
    assert len(meas) >= 0.5 * span * 2000
    assert st["commands"] == 40 and st["watchdog_tripped"] and st["held_v"] == [0.0, 0.0]
    assert [e.code for _, e in errors] == [Status.WATCHDOG], errors
    (t_wd, wd), = errors
    assert "outputs driven to zero" in wd.text and "watchdog" in "".join(pl.err)
    # it tripped after the 0.2 s watchdog, never before (a lower bound no load can break); that it
    # tripped at all is the condition waited for above (5 s: any load's margin)
    assert 0.2 <= t_wd - t_stop, t_wd - t_stop
    print(f"watchdog tripped {t_wd - t_stop:.3f} s after the last command")
    # held: between the last command and the watchdog the tube sits near 30 V x its static gain
    # (the first mode, 835 Hz with zeta 0.005, rings +-100 % about it and decays in ~40 ms);
    # zeroed: 0.3 s after the watchdog, the ring-down is e^-8 of that
    target = 30.0 * test_model.static_gain()[0, 0]
    held = [r.wx for t, r in meas if t_stop + 0.1 <= t <= t_wd]
    after = [r.wx for t, r in meas if t >= t_wd + 0.3]
    assert held and after
    assert abs(np.mean(held) / target - 1) < 0.3
    assert abs(np.mean(after)) < 0.05 * target
