"""Never report success on a wrecked scan: what the *plant* receives stays in range,
every stop ramps to 0 V while the driver lives (paced in real time), a loop that cannot keep its
period faults, saturation is a result, bad input is refused before any voltage, provenance."""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from ports import closed_port

from drivers.base import DriverFault
from drivers.sim import SimDriver
from plant_sim.schema import ConfigError
from scanctl.config.controller import ControllerSettings
from scanctl.config.job import load_job, parse_job
from scanctl.config.loop import LoopSettings
from scanctl.config.scanner import load_scanner
from scanctl.feedback.laws import AxisController
from scanctl.runtime.loop import ControlLoop
from scanctl.runtime.run import run_job, setup

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
JOB = load_job(CONFIGS / "jobs" / "paper-raster.yaml")
PY = sys.executable


class Spy(SimDriver):
    """The in-process plant, recording what the *plant chain* was given (after the driver's clamp
    and everything else the driver does), when, and optionally late or failing at a tick."""

    def __init__(self, *a, late_s=None, die_at: int | None = None, nan_at: int | None = None, **k):
        super().__init__(*a, **k)
        self.applied: list[tuple[float, float, float]] = []  # (perf time, ux, uy) at the plant
        self.late_s = late_s or (lambda tick: 0.0)
        self.die_at, self.nan_at = die_at, nan_at
        apply, apply_at = self.chain.apply, self.chain.apply_at

        def spy(tick, ux, uy):
            self.applied.append((time.perf_counter(), ux, uy))
            apply(tick, ux, uy)

        def spy_at(tick, t, ux, uy):  # in real time the plant takes each command at its arrival
            self.applied.append((time.perf_counter(), ux, uy))
            apply_at(tick, t, ux, uy)

        self.chain.apply, self.chain.apply_at = spy, spy_at

    def read(self, tick):
        d = self.late_s(tick)
        if d > 0:
            t = time.perf_counter() + d
            while time.perf_counter() < t:
                pass
        if self.die_at is not None and tick == self.die_at:
            raise DriverFault("plant lost (test)")
        return super().read(tick)

    def write(self, tick, ux, uy):
        if self.nan_at is not None and tick == self.nan_at:
            self.nan_at, ux = None, float("nan")  # once: the ramp's commands are good
        return super().write(tick, ux, uy)


def small_loop(nominal_model, Ts=1e-3, n=60, amp=20.0, **loop):
    u = np.zeros((n, 2))
    u[:, 0] = amp * np.sin(np.linspace(0, np.pi, n)) + amp  # far from 0 when a stop comes
    faults = {k: loop.pop(k) for k in ("late_s", "die_at", "nan_at") if k in loop}
    drv = Spy(nominal_model, Ts, 150.0, **faults)
    lp = ControlLoop(drv, Ts, u, np.zeros((n, 2)), False, ControllerSettings(),
                     LoopSettings(**{"ramp_s": 5 * Ts, **loop}))
    lp.arm()
    return lp, drv


def ramp_of(drv: Spy, ticks: int) -> np.ndarray:
    return np.array([(ux, uy) for _, ux, uy in drv.applied[ticks:]])


def test_every_axis_and_sign_is_clamped_at_the_plant(nominal_model):
    """A command beyond the range on either axis, either sign, reaches the plant as exactly that
    sign's limit (a negative y too), each clamp counted; one within the range passes unchanged."""
    drv = Spy(nominal_model, 1e-3, 20.0)
    drv.prepare(8)
    drv.open()
    cmds = [(25.0, 0.0), (-25.0, 0.0), (0.0, 25.0), (0.0, -25.0), (-1e6, -30.0), (19.5, -19.5)]
    for n, (ux, uy) in enumerate(cmds):
        drv.read(n)
        drv.write(n, ux, uy)
    got = [(ux, uy) for _, ux, uy in drv.applied]
    assert got == [(20.0, 0.0), (-20.0, 0.0), (0.0, 20.0), (0.0, -20.0), (-20.0, -20.0), (19.5, -19.5)]
    assert drv.clamps == 6


@pytest.mark.parametrize("policy, late_ticks, expect", [
    ({"max_overruns": 100, "max_consecutive_overruns": 3}, range(10, 60), "in a row"),  # 4 in a row
    ({"max_overruns": 4, "max_consecutive_overruns": 100}, range(10, 60, 2), "5 ticks later"),  # 5 in all
])
def test_a_late_loop_faults_and_ramps_what_the_plant_gets_to_zero(nominal_model, policy, late_ticks, expect):
    Ts = 1e-3
    late = set(late_ticks)
    # the delay sits in the read, after the converter sampled at the deadline: the sample is 2.2
    # periods old, four late ticks in a row 8.8 periods, so the stale check (2 periods by default)
    # is set far past it (a loaded machine's own stalls of a few ms on top), to test the policy
    lp, drv = small_loop(nominal_model, Ts, clock="realtime", late_s=lambda t: 2.2 * Ts if t in late else 0.0,
                         max_sample_age_s=100 * Ts, **policy)
    out = lp.run()
    assert out.state.value == "faulted" and out.reason == "fault" and expect in out.error
    assert out.ticks < 60 and lp.ramp_ticks == 5
    ramp = ramp_of(drv, out.ticks)
    start = np.array(drv.applied[out.ticks - 1][1:])
    assert np.abs(start).max() > 5.0  # it was driving the tube when it faulted
    # the plant got a linear ramp from the last command to exactly 0 V
    np.testing.assert_allclose(ramp, np.outer(1 - np.arange(1, 6) / 5, start), atol=1e-12)
    assert tuple(ramp[-1]) == (0.0, 0.0)


class FakeClock:
    """The wall clock as the loop reads it (``time.perf_counter``, ``monotonic``, ``sleep`` and
    their ``_ns`` forms), made virtual: every read moves it on by ``step`` s (a spin ends), a sleep
    by exactly its argument, and :meth:`lose` by a stretch of time a tick took (late on purpose,
    however loaded the machine is)."""

    def __init__(self, step: float = 2e-6):
        self.t, self.step = 1000.0, step

    def now(self) -> float:
        self.t += self.step
        return self.t

    def sleep(self, d: float) -> None:
        self.t += max(0.0, d)

    def lose(self, d: float) -> None:
        self.t += d

    def install(self, monkeypatch) -> FakeClock:
        for name in ("perf_counter", "monotonic"):
            monkeypatch.setattr(time, name, self.now)
            monkeypatch.setattr(time, f"{name}_ns", lambda: int(self.now() * 1e9))
        monkeypatch.setattr(time, "sleep", self.sleep)
        return self


def test_scattered_late_ticks_do_not_fault_a_realtime_loop(nominal_model, monkeypatch):
    """``max_consecutive_overruns: 3`` is about late ticks *in a row*: ten late ticks, each on its
    own (the next tick on time again), under ``max_overruns: 100`` run to the end, and every one
    is counted. On a virtual clock: tick ``t`` loses 2.5 periods, so tick ``t + 1`` starts 1.5
    periods late (an overrun) and tick ``t + 2`` on time (the schedule is absolute)."""
    clock = FakeClock().install(monkeypatch)
    Ts, n = 1e-3, 120
    late = set(range(5, 105, 10))
    # the lost time comes after the converter sampled at the deadline: those samples are 2.5
    # periods old, so the stale check is set past that, to test the overrun policy alone
    policy = {"max_overruns": 100, "max_consecutive_overruns": 3, "max_sample_age_s": 10 * Ts}
    lp, drv = small_loop(nominal_model, Ts, n=n, clock="realtime", **policy)
    read = drv.read

    def slow_read(tick):
        if tick in late:
            clock.lose(2.5 * Ts)
        return read(tick)

    drv.read = slow_read
    out = lp.run()
    assert out.state.value == "stopped" and out.reason == "done", out.error
    assert out.ticks == n and out.overruns == len(late)
    # four late ticks in a row (each losing 2.5 periods) fault it
    clock = FakeClock().install(monkeypatch)
    lp, drv = small_loop(nominal_model, Ts, n=n, clock="realtime", **policy)
    read2 = drv.read
    drv.read = lambda tick: (clock.lose(2.5 * Ts) if 40 <= tick < 44 else None, read2(tick))[1]
    out = lp.run()
    assert out.state.value == "faulted" and "in a row" in out.error and out.ticks < n


def test_the_ramp_is_paced_in_realtime_and_not_in_lockstep(nominal_model):
    Ts = 2e-3
    lp, drv = small_loop(nominal_model, Ts, n=20, clock="realtime", ramp_s=10 * Ts)
    lp.run()
    times = np.array([t for t, _, _ in drv.applied])
    gaps = np.diff(times[19:])  # from the last job tick through the ramp
    # every ramp tick waits for its deadline t0 + n Ts (a late one is followed by a short gap:
    # the schedule is absolute), so the last of the 10 ramp ticks (tick 29) arrives no earlier
    # than 29 periods after t0; a lower bound only, which no load can break (a loaded machine
    # makes ticks late, never early)
    assert len(gaps) == 10
    assert times[-1] - lp._t0 >= 29 * Ts
    lp, drv = small_loop(nominal_model, Ts, n=20, clock="lockstep", ramp_s=10 * Ts)
    lp.run()
    times = np.array([t for t, _, _ in drv.applied])
    assert times[-1] - times[19] < 5 * Ts  # lockstep runs on virtual time


def test_a_refused_command_ramps_and_a_lost_driver_gets_one_zero(nominal_model):
    lp, drv = small_loop(nominal_model, nan_at=30)
    out = lp.run()
    assert out.state.value == "faulted" and "non-finite" in out.error
    assert lp.ramp_ticks == 5 and tuple(ramp_of(drv, 30)[-1]) == (0.0, 0.0)
    lp, drv = small_loop(nominal_model, die_at=30)
    out = lp.run()
    assert out.state.value == "faulted" and "lost" in out.error and lp.ramp_ticks == 0
    assert drv.last_command == (0.0, 0.0)  # the driver's last word to the backend


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(limit=st.floats(5.0, 60.0), amp=st.floats(0.0, 80.0), stop=st.sampled_from(["end", "cancel", "late"]),
       late_every=st.integers(2, 7), clock=st.sampled_from(["lockstep", "realtime"]))
def test_whatever_the_lateness_the_plant_stays_in_range_and_ends_at_zero(nominal_model, limit, amp, stop,
                                                                         late_every, clock):
    """The voltage the plant receives (not what the driver reports) never exceeds the range,
    and every stop with a live driver ends at 0 V through the ramp."""
    Ts, n = 5e-4, 40
    u = np.zeros((n, 2))
    u[:, 0] = np.linspace(0, amp, n)
    u[:, 1] = -u[:, 0]
    # 2.5 periods inside tick t make tick t + 1 start 1.5 periods late: an overrun
    late = (lambda t: 2.5 * Ts if t % late_every == 0 else 0.0) if stop == "late" else None
    drv = Spy(nominal_model, Ts, limit, late_s=late)
    lp = ControlLoop(drv, Ts, u, np.zeros((n, 2)), False, ControllerSettings(),
                     LoopSettings(clock=clock, ramp_s=4 * Ts, max_consecutive_overruns=0 if stop == "late"
                                  else 3))
    lp.arm()
    if stop == "cancel":
        orig = drv.read
        drv.read = lambda t: (lp.cancel() if t == n // 2 else None, orig(t))[1]
    out = lp.run()
    got = np.array([(a, b) for _, a, b in drv.applied])
    assert np.abs(got).max() <= limit
    assert tuple(got[-1]) == (0.0, 0.0) and lp.ramp_ticks == 4
    if stop == "late" and clock == "realtime":
        assert out.state.value == "faulted"
    assert out.clamps == int(np.sum(np.abs(u[: out.ticks]) > limit))


def test_anti_windup_stops_the_integrator_at_a_saturation():
    """Saturated in the direction of the error, the integrator holds; without anti-windup it
    winds up and the output overshoots long after the saturation ends."""
    s = ControllerSettings(kp=0.0, ki=1000.0, damping="none")
    for aw, grows in ((True, False), (False, True)):
        c = AxisController(replace(s, antiwindup=aw), 1e-4)
        for _ in range(100):
            c.update(1.0, 1.0)  # error +1, output saturated high
        assert (c.integ > 1e-3) is grows, (aw, c.integ)
        before = c.integ
        c.update(1.0, -1.0)  # saturated the other way: integrating is allowed again
        assert c.integ > before


def test_saturation_is_a_result(tmp_path, model_cache):
    """Feedback alone on the paper raster with a ±60 V amplifier: the plan fits (the x edge needs
    51.6 V), the loop's transients do not (measured: 182 clamps, 1.8 ms at the limit per axis)."""
    sc = load_scanner(CONFIGS / "scanner-sil.yaml")
    s = setup(replace(JOB, control=replace(JOB.control, mode="feedback")), replace(sc, limit_v=60.0))
    m = run_job(s)
    assert m["state"] == "stopped" and m["reason"] == "done"
    assert m["saturated"] and m["clamps"] > 0 and m["saturation"]["time_at_limit_s"]["x"] > 0
    # the command line says so, and exits 4
    sraw = yaml.safe_load((CONFIGS / "scanner-sil.yaml").read_text())
    sraw["amplifier"]["limit_v"] = 60.0
    for k in ("design_model", "plant_model"):
        sraw["scanner"][k] = str((CONFIGS / sraw["scanner"][k]).resolve())
    (tmp_path / "scanner.yaml").write_text(yaml.safe_dump(sraw))
    r = subprocess.run([PY, "-m", "scanctl.cli", "run", "--mode", "feedback", "--scanner",
                        str(tmp_path / "scanner.yaml"), "--backend", "sim", "--results", str(tmp_path / "r")],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 4, r.stderr
    assert "SATURATED" in r.stdout and "saturated" in r.stderr


def run_cli(*args, cwd=None, timeout=300):
    return subprocess.run([PY, "-m", "scanctl.cli", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=timeout)


def test_results_are_complete_described_and_readable(tmp_path, model_cache):
    out = tmp_path / "res"
    r = run_cli("run", "--backend", "sim", "--json", "-q", "--results", str(out))
    assert r.returncode == 0, r.stderr
    m = json.loads(r.stdout)
    with np.load(out / "run.npz") as z:
        n = z["t"].size
        assert all(z[k].shape[0] == n for k in z.files if k != "meta")
        e = z["w"] - z["w_des"]  # one length: this works
        assert np.isnan(e[z["ramp"]]).all() and not np.isnan(e[~z["ramp"]]).any()
        assert int(z["ramp"].sum()) == m["ramp_ticks"] == 100 and not z["active"][z["ramp"]].any()
        meta = json.loads(str(z["meta"]))
    p = m["provenance"]
    assert meta == json.loads(json.dumps(p))
    assert p["job_hash"] == m["job_hash"] and p["scanner"]["sha256"] and p["design_model"]["hash"]
    sc = load_scanner(CONFIGS / "scanner-sil.yaml")
    assert p["plant_model"]["hash"] and p["controller"]["kp"] == sc.controller.kp
    assert p["seeds"]["sensor_noise"] == sc.sensor.seed
    assert p["versions"]["scanctl"] and p["versions"]["numpy"]
    mask = os.umask(0)
    os.umask(mask)
    for f in ("run.npz", "metrics.json", "table.npz"):
        assert stat.S_IMODE((out / f).stat().st_mode) == 0o666 & ~mask, f
    # an earlier run's folder is refused unless --force; nothing runs before the refusal
    r = run_cli("run", "--backend", "sim", "-q", "--results", str(out))
    assert r.returncode == 2 and "--results" in r.stderr and "--force" in r.stderr
    assert run_cli("run", "--backend", "sim", "-q", "--results", str(out), "--force").returncode == 0


@pytest.mark.parametrize("case", ["results_is_a_file", "rrd_under_a_file", "tube_in_mm", "range_in_m",
                                  "status_without_tcp", "daemon_without_tcp"])
def test_bad_input_is_a_field_and_a_reason_before_any_voltage(tmp_path, model_cache, case):
    f = tmp_path / "a_file"
    f.write_text("x")
    if case == "results_is_a_file":
        r = run_cli("run", "--backend", "sim", "--results", str(f), "--json")
        field = "--results"
    elif case == "rrd_under_a_file":
        r = run_cli("run", "--backend", "sim", "--results", str(tmp_path / "r"), "--rrd", str(f / "x.rrd"))
        field = "--rrd"
    elif case == "tube_in_mm":
        raw = yaml.safe_load((CONFIGS / "tube-nominal.yaml").read_text())
        raw["tube"]["length"] = 30
        (tmp_path / "materials.yaml").write_text((CONFIGS / "materials.yaml").read_text())
        (tmp_path / "t.yaml").write_text(yaml.safe_dump(raw))
        r = run_cli("model", "build", str(tmp_path / "t.yaml"), "--json")
        field = "tube.length"
        assert "SI units" in r.stderr and json.loads(r.stdout)["field"] == field
    elif case == "range_in_m":
        raw = yaml.safe_load((CONFIGS / "jobs" / "paper-raster.yaml").read_text())
        raw["scan"]["range"] = [20.0, 20.0]
        (tmp_path / "j.yaml").write_text(yaml.safe_dump(raw))
        r = run_cli("run", str(tmp_path / "j.yaml"), "--backend", "sim", "--json")
        field = "scan.range[0]"
        assert "SI units" in r.stderr
    elif case == "status_without_tcp":
        r = run_cli("status", "--connect", f"127.0.0.1:{closed_port()}", "--timeout", "1")  # no tcp/
        field = "endpoint"
    else:
        r = run_cli("daemon", "--listen", f"127.0.0.1:{closed_port()}", "--backend", "sim",
                    "--results", str(tmp_path / "d"),
                    timeout=60)
        field = "endpoint"
    assert r.returncode == 2, (r.returncode, r.stderr[-1500:])
    assert f"error: {field}: " in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "r").exists()  # nothing ran


def test_the_amplifier_gain_is_part_of_the_plan(tmp_path, model_cache):
    """With ``dac.amp_gain: 2`` the table commands half the volts, the tube gets the planned
    ones, the feedforward is as good as with 1, and ``u_peak_v`` is the tube's."""
    out = {}
    for g in (1.0, 2.0):
        sc = load_scanner(CONFIGS / "scanner-nominal.yaml")
        sc = replace(sc, dac=replace(sc.dac, amp_gain=g))
        drivers = []
        s = setup(replace(JOB, control=replace(JOB.control, mode="feedforward")), sc)

        def make(s, Ts, drivers=drivers):
            d = Spy(s.design, Ts, s.scanner.command_limit_v, s.sensor, s.dac)
            drivers.append(d)
            return d
        out[g] = (run_job(s, make), drivers[0])
    (m1, d1), (m2, d2) = out[1.0], out[2.0]
    for ax in ("x", "y"):
        assert m2["rms_error_m"][ax] == pytest.approx(m1["rms_error_m"][ax], rel=0.05)
        assert m2["rms_error_m"][ax] < 1e-9
        assert m2["u_peak_v"][ax] == pytest.approx(m1["u_peak_v"][ax], rel=1e-3)
    cmd1, cmd2 = (np.abs([(a, b) for _, a, b in d.applied]).max() for d in (d1, d2))
    assert cmd2 == pytest.approx(cmd1 / 2, rel=1e-3)  # commanded; the tube sees 2x that
    assert d2.limit_v == 75.0


def test_model_frf_finds_the_true_peak(model_cache, test_model):
    from scipy.optimize import minimize_scalar

    from plant_sim.commands import frf_table

    tab = frf_table(test_model, 10.0, 20000.0, 400)
    mag = np.array(tab["x_to_x"]["mag_m_per_v"])
    k = int(np.argmax(mag))
    f0 = tab["f_hz"][k]
    best = minimize_scalar(lambda f: -abs(test_model.frf(np.array([f]))[0, 0, 0]),
                           bounds=(0.99 * f0, 1.01 * f0), method="bounded", options={"xatol": 1e-6})
    assert mag[k] == pytest.approx(-best.fun, rel=1e-3) and f0 == pytest.approx(best.x, rel=1e-3)


def test_print_run_never_fails_on_a_partial_run(model_cache, capsys):
    from scanctl.cli.run import print_run

    sc = load_scanner(CONFIGS / "scanner-nominal.yaml")
    s = setup(replace(JOB, control=replace(JOB.control, mode="feedforward")), sc)
    loops = []

    def make(s, Ts):
        d = Spy(s.design, Ts, s.scanner.command_limit_v, s.sensor, s.dac, die_at=5)
        return d
    m = run_job(s, make, on_loop=loops.append)
    assert m["state"] == "faulted" and m["rms_error_m"]["x"] is None
    print_run(m)
    assert "n/a" in capsys.readouterr().out


def test_a_plan_the_planner_changed_is_said_by_run(tmp_path, model_cache):
    raw = yaml.safe_load((CONFIGS / "jobs" / "paper-raster.yaml").read_text())
    raw["scan"]["transition_s"] = 0.1e-3
    raw["control"]["mode"] = "feedforward"
    (tmp_path / "j.yaml").write_text(yaml.safe_dump(raw))
    r = run_cli("run", str(tmp_path / "j.yaml"), "--backend", "sim", "--results", str(tmp_path / "r"))
    assert r.returncode == 0, r.stderr
    assert "transition lengthened from 0.1 ms" in r.stdout and "planner: transition lengthened" in r.stderr


def sil_scanner(tmp_path, **sections) -> Path:
    """configs/scanner-sil.yaml with ``sections`` merged in (model paths made absolute)."""
    raw = yaml.safe_load((CONFIGS / "scanner-sil.yaml").read_text())
    for k in ("design_model", "plant_model"):
        raw["scanner"][k] = str(CONFIGS / raw["scanner"][k])
    for name, keys in sections.items():
        raw[name] = {**(raw.get(name) or {}), **keys}
    (tmp_path / "sc.yaml").write_text(yaml.safe_dump(raw))
    return tmp_path / "sc.yaml"


def test_realtime_zenoh_refuses_a_rate_it_cannot_serve(tmp_path, model_cache):
    """50 kHz is a 20 µs period; the per-tick Zenoh path's round trip is ~100 µs and more (measured
    here: bench/sil.py, bench/realtime.py), so over ``backend.link: zenoh`` (a plant on another
    machine) the run is refused, with the measured numbers, before any command is sent."""
    sc = sil_scanner(tmp_path, backend={"link": "zenoh"})
    r = run_cli("run", "--scanner", str(sc), "--clock", "realtime", "--json",
                "--results", str(tmp_path / "r"), timeout=120)
    assert r.returncode == 2, r.stderr[-1500:]
    body = json.loads(r.stdout)
    assert body["field"] == "control.rate_hz" and "round trip" in body["error"]
    assert not (tmp_path / "r").exists()


def test_feedforward_and_uncompensated_need_no_controller_at_any_rate(model_cache):
    """A rate where the shipped notch (10.2 kHz) is above Nyquist: modes without feedback run."""
    sc = load_scanner(CONFIGS / "scanner-sil.yaml")
    for mode in ("feedforward", "uncompensated"):
        job = parse_job({**JOB.to_dict(), "control": {"mode": mode, "rate_hz": 20000}})
        m = run_job(setup(job, sc))
        assert m["reason"] == "done", m["error"]
    # fixed gains for 50 kHz do not suit 20 kHz (their notch is above Nyquist): a clear error
    from scanctl.config.controller import parse_controller

    fixed = parse_controller({"damping": "velocity", "velocity": {"gain": 1484.1, "cutoff_hz": 3022.37},
                              "notch": {"freq_hz": 10156.3, "zeta_zero": 0.0164, "zeta_pole": 1.3}})
    job = parse_job({**JOB.to_dict(), "control": {"mode": "2dof", "rate_hz": 20000}})
    with pytest.raises(ConfigError) as exc:
        run_job(setup(job, replace(sc, controller=fixed)))
    assert exc.value.field == "controller.notch.freq_hz"


def test_realtime_zenoh_serves_a_rate_it_can(tmp_path, model_cache):
    """The Zenoh driver's realtime read path: a feedforward raster at 200 Hz (a 5 ms period, well
    above the measured round trip, 0.3-1.2 ms on this loaded 2-core machine) runs to its end
    through the plant process, paced by the wall clock."""
    raw = yaml.safe_load((CONFIGS / "jobs" / "paper-raster.yaml").read_text())
    raw["scan"].update(lines=4, fast_axis_hz=2.5, transition_s=40e-3)
    raw["control"].update(mode="feedforward", rate_hz=200)
    (tmp_path / "j.yaml").write_text(yaml.safe_dump(raw))
    # the plant process publishes a sample each period; a loaded 2-core machine stalls either
    # process for 1-12 ms (measured), more than the default age limit of two 5 ms periods: this
    # test is of the read path, so it allows 20 periods (the stale fault has its own tests)
    sc = sil_scanner(tmp_path, loop={"max_sample_age_s": 0.1})
    r = run_cli("run", str(tmp_path / "j.yaml"), "--scanner", str(sc), "--clock", "realtime", "--json", "-q",
                "--results", str(tmp_path / "r"), timeout=120)
    assert r.returncode == 0, r.stderr[-1500:]
    m = json.loads(r.stdout)
    assert m["reason"] == "done" and m["ticks"] == m["ticks_planned"] and m["clock"] == "realtime"
    # wall-clock paced: the job took about its planned duration
    assert m["elapsed_s"] >= 0.9 * m["ticks"] / 200.0
    # the measurements came back: the tube moved as planned (the coupled test tube, open loop,
    # and a free-running plant a round trip behind: microns of travel, not nm of accuracy)
    assert m["rms_error_m"]["x"] < 1e-6 and m["rms_error_m"]["y"] < 2e-6
