"""The loop on the device: a program compiled on the host, run by the (emulated) device, equal to
the host loop in lockstep to the bit; a bad program refused at upload naming its field."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from plant_sim.schema import ConfigError
from plant_sim.sil.device import Device, encode, validate
from scanctl.config.controller import parse_controller
from scanctl.config.job import load_job
from scanctl.config.loop import LoopSettings
from scanctl.config.scanner import load_scanner
from scanctl.runtime.backends import driver_factory
from scanctl.runtime.device import _source, compile_program
from scanctl.runtime.run import run_job, setup

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
# the scanner's 50 kHz fixed gains (configs/scanner-sil.yaml's comment): PI, velocity, notch
GAINS = {"kp": 84242.7, "ki": 2.02533e+10, "damping": "velocity",
         "velocity": {"gain": 1484.1, "cutoff_hz": 3022.37, "zeta": 0.0468044},
         "notch": {"freq_hz": 10156.3, "zeta_zero": 0.016365, "zeta_pole": 1.3049}}


def short_setup(mode: str = "2dof", lines: int = 2, fixed: bool = True):
    job = load_job(CONFIGS / "jobs" / "paper-raster.yaml")
    job = replace(job, scan=replace(job.scan, lines=lines), control=replace(job.control, mode=mode))
    s = setup(job, load_scanner(CONFIGS / "scanner-sil.yaml"))
    return replace(s, controller=parse_controller(GAINS)) if fixed else s


@pytest.mark.parametrize("mode", ["2dof", "feedforward"])
def test_the_device_loop_equals_the_host_loop_to_the_bit(tmp_path, test_model, nominal_model, mode):
    s = short_setup(mode, fixed=mode == "2dof")  # feedforward: the scanner's own (gains: auto) section
    host = run_job(s, driver_factory("sim"), results_dir=tmp_path / "host")
    dev = run_job(s, driver_factory("device"), results_dir=tmp_path / "device")
    a, b = np.load(tmp_path / "host" / "run.npz"), np.load(tmp_path / "device" / "run.npz")
    for k in ("t", "w_ref", "w", "u_ff", "u_fb", "u", "w_des"):
        assert np.array_equal(a[k], b[k], equal_nan=True), k
    assert host["state"] == dev["state"] == "stopped" and host["reason"] == dev["reason"] == "done"
    assert host["rms_error_m"] == dev["rms_error_m"] and dev["final_command_v"] == [0.0, 0.0]
    assert json.loads((tmp_path / "device" / "metrics.json").read_text())["ticks"] == host["ticks"]


def program(**over) -> dict:
    u = np.zeros((20, 2))
    p = compile_program(2e-5, u, u.copy(), True, parse_controller(GAINS), LoopSettings(), (True, True),
                        150.0, 1)
    p.update(over)
    return p


def test_a_program_round_trips_and_a_bad_one_names_its_field():
    p = validate(__import__("plant_sim.sil.device", fromlist=["decode"]).decode(encode(program())))
    assert p.ticks == 20 and p.n_ramp == 100 and p.controller["x"]["A"].shape == (5, 5)
    bad_A = program()
    bad_A["controller"]["x"] = dict(bad_A["controller"]["x"], A=np.zeros((2, 3)))
    tweaked = program()
    y = tweaked["controller"]["y"]
    tweaked["controller"]["y"] = dict(y, D=y["D"] * (1 + 1e-15))
    cases = [(program(version=3), "program.version"),
             (program(u_ff=np.full((20, 2), np.nan)), "program.u_ff"),
             (program(u_ff=np.full((20, 2), 200.0)), "program.u_ff"),
             (program(w_ref=np.zeros((19, 2))), "program.w_ref"),
             (program(Ts=0.0), "program.Ts"),
             (program(n_ramp=0), "program.n_ramp"),
             (program(axes=[True]), "program.axes"),
             (bad_A, "program.controller.x"),
             (tweaked, "program.controller.y")]  # valid, but not the coefficients this device runs
    dev = Device(lambda *a: {}, accept=_source)
    for raw, field in cases:
        with pytest.raises(ConfigError) as e:
            dev.upload(encode(raw))
        assert e.value.field == field, (field, e.value)
    with pytest.raises(ConfigError) as e:
        dev.upload(b"not a program")
    assert e.value.field == "program"


def test_the_devices_direct_mode_keeps_the_contract(tmp_path, capsys, test_model, nominal_model):
    from scanctl.cli.main import main

    assert main(["driver", "check", "device", "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert not out["failed"]


def test_the_device_in_the_plant_process_equals_the_host_loop_over_plain_zenoh(tmp_path, test_model,
                                                                               nominal_model):
    """The embedded plant process (a real process on loopback) runs the program next to its plant:
    only the program goes up and the recording comes down, and the result is the host loop's to
    the bit; a bad program is refused by the process naming the field."""
    s = short_setup("2dof")
    s = replace(s, scanner=replace(s.scanner, backend=replace(s.scanner.backend, kind="device",
                                                              sections={"device": {"target": "zenoh"}})))
    host = run_job(s, driver_factory("sim"), results_dir=tmp_path / "host")
    seen = []
    from scanctl.runtime.hooks import RunHooks
    from scanctl.runtime.run import Run

    dev = Run(s, driver_factory("device"), tmp_path / "device",
              RunHooks(progress=lambda n, N: seen.append((n, N)))).run()
    a, b = np.load(tmp_path / "host" / "run.npz"), np.load(tmp_path / "device" / "run.npz")
    for k in ("t", "w", "u_fb", "u"):
        assert np.array_equal(a[k], b[k]), k
    assert dev["reason"] == "done" and dev["rms_error_m"] == host["rms_error_m"]
    # progress streamed from the device up to its last 5 % step (the Run reports every 5 %)
    N = host["ticks"]
    assert seen and seen[-1][1] == N and N - N // 20 <= seen[-1][0] <= N

    from drivers.registry import kind
    from scanctl.runtime.backends import driver_context, kind_settings
    from scanctl.runtime.device import DeviceDriver

    k = kind("device")
    drv = DeviceDriver(driver_context(s, 2e-5, kind_settings("device", k, s)))
    drv.open()
    try:
        with pytest.raises(ConfigError) as e:
            drv.device.upload(encode(program(n_ramp=0)))
        assert e.value.field == "program.n_ramp"
    finally:
        drv.close()


def test_the_recording_streams_into_the_runs_record_while_the_device_runs():
    """What the live views read (``loop.rec`` up to ``rec.n``: the daemon's state telemetry behind
    ``scanctl watch``, the Rerun stream) fills while the device runs, chunk by chunk, with the
    device's values; here a device whose loop records a tick per millisecond."""
    import threading
    import time

    from drivers.base import Driver
    from scanctl.runtime.device import DeviceLoop
    from scanctl.runtime.loop import Recording

    N, n_ramp = 60, 1

    def slow_firmware(p, cancel, publish):
        rec = Recording.allocate(N + n_ramp + 1)
        for n in range(N + n_ramp):
            rec.t[n], rec.w[n], rec.u[n] = n * p.Ts, (n * 1e-9, -n * 1e-9), (0.0, 0.0)
            rec.n = n + 1
            publish({"n": rec.n, "rec": rec})
            time.sleep(1e-3)
        out = {"state": "stopped", "reason": "done", "ticks": N, "elapsed_s": 0.06, "overruns": 0,
               "clamps": 0, "error": None}
        return {"outcome": out, **rec.trimmed(), "n_ramp": n_ramp}

    class Stub(Driver):
        seed = 0
        device = Device(slow_firmware)

    drv = Stub(150.0)
    u = np.zeros((N, 2))
    loop = DeviceLoop(drv, 2e-5, u, u, False, parse_controller({}), LoopSettings(ramp_s=2e-5))
    loop.arm()
    seen = []
    done = threading.Event()

    def watch():  # a live view: what it can read while the run is on
        while not done.is_set():
            seen.append(loop.rec.n)
            time.sleep(2e-3)

    t = threading.Thread(target=watch)
    t.start()
    out = loop.run()
    done.set()
    t.join()
    assert out.reason == "done" and loop.rec.n == N + n_ramp
    assert any(0 < n < N for n in seen), seen  # part of it, before the end
    assert np.array_equal(loop.rec.w[:N, 0], np.arange(N) * 1e-9)


def test_the_supervisor_stops_the_device_at_the_hosts_tick(tmp_path, test_model, nominal_model):
    """A sensor whose full scale (4 µm) the 20 µm raster leaves: the host loop's supervisor stops
    it at the first reading past the scale; the device's own supervisor (its parameters in the
    program) fires the same rule on the same tick, and the device ramps."""
    s = short_setup("feedforward")
    s = replace(s, sensor=replace(s.sensor, adc_range_m=4e-6))
    host = run_job(s, driver_factory("sim"), results_dir=tmp_path / "host")
    dev = run_job(s, driver_factory("device"), results_dir=tmp_path / "device")
    assert host["exit_code"] == dev["exit_code"] == 5
    assert dev["supervisor"]["rule"] == host["supervisor"]["rule"] == "over-range"
    assert dev["supervisor"]["tick"] == host["supervisor"]["tick"]
    assert dev["final_command_v"] == [0.0, 0.0] and dev["state"] == "faulted"
