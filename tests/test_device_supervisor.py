"""The supervisor on the device: its parameters travel in the program, the device checks every
tick and stops at the tick a rule fires, as the host loop does — in lockstep the two runs are
the same to the bit, the stop included; a version 1 program (no supervisor) runs as it did."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from test_device import program, short_setup

import scanctl.runtime.prepare as prepare
from plant_sim.schema import ConfigError
from plant_sim.sil.device import Device, encode
from scanctl.feedback.envelope import Envelope
from scanctl.runtime.backends import driver_factory
from scanctl.runtime.device import _source, firmware
from scanctl.runtime.run import run_job

KEYS = ("t", "w_ref", "w", "u_ff", "u_fb", "u", "w_des")


def same_runs(tmp_path, s, target: str = "sil"):
    """The job on the host loop and on the device (``backend.device.target``); both results."""
    host = run_job(s, driver_factory("sim"), results_dir=tmp_path / "host")
    sd = replace(s, scanner=replace(s.scanner, backend=replace(s.scanner.backend, kind="device",
                                                               sections={"device": {"target": target}})))
    dev = run_job(sd, driver_factory("device"), results_dir=tmp_path / "device")
    a, b = np.load(tmp_path / "host" / "run.npz"), np.load(tmp_path / "device" / "run.npz")
    for k in KEYS:
        assert np.array_equal(a[k], b[k], equal_nan=True), k
    return host, dev


def test_the_device_stops_at_the_tick_the_sensor_over_ranges_with_the_loop_closed(tmp_path, test_model,
                                                                                  nominal_model):
    """A 4 µm full scale the 20 µm raster leaves, in 2dof (the envelope travels too): the device
    stops at the host loop's tick, with its rule, axis and message, and the recordings (the stop
    ramp included) are the host's to the bit: the device did not run on past the stop."""
    s = short_setup("2dof")
    s = replace(s, sensor=replace(s.sensor, adc_range_m=4e-6))
    host, dev = same_runs(tmp_path, s)
    assert host["exit_code"] == dev["exit_code"] == 5 and dev["state"] == "faulted"
    assert dev["supervisor"] == host["supervisor"] and dev["supervisor"]["rule"] == "over-range"
    assert dev["ticks"] == host["ticks"] == dev["supervisor"]["tick"] + 1
    assert dev["final_command_v"] == [0.0, 0.0]


@pytest.fixture
def tight_envelope(monkeypatch):
    """The design's predicted envelope, a twentieth of itself: the healthy closed loop is then out
    of it within the raster (the supervisor's instability rules fire on a loop that is not one)."""
    real = prepare.predict_envelope

    def tight(*a, **k) -> Envelope:
        e = real(*a, **k)
        f = 0.05
        return Envelope(e.peak_t * f, e.band_t * f, tuple(v * f for v in e.noise_peak_v),
                        tuple(v * f for v in e.noise_band_rms_v), e.band_hz, e.window_s)

    monkeypatch.setattr(prepare, "predict_envelope", tight)


def test_the_device_in_the_plant_process_stops_at_the_hosts_tick_when_the_loop_leaves_its_envelope(
        tmp_path, test_model, nominal_model, tight_envelope):
    """Over plain Zenoh (the device in the embedded plant process, a real process on loopback):
    the supervisor's ``unstable`` rule stops the device at the host loop's tick."""
    host, dev = same_runs(tmp_path, short_setup("2dof"), target="zenoh")
    assert host["supervisor"]["rule"] == "unstable", host["supervisor"]
    assert dev["supervisor"] == host["supervisor"] and dev["exit_code"] == 5
    assert dev["ticks"] == host["ticks"] < host["supervisor"]["tick"] + 2


def test_a_version_1_program_runs_without_a_supervisor_and_a_bad_one_names_its_field(test_model):
    """Version 1 has no supervisor: it runs to its end where version 2's supervisor stops it."""
    from scanctl.runtime.supervisor import Supervisor

    u = np.zeros((40, 2))
    u[:, 0] = np.linspace(0.0, 20.0, 40)  # the x command ramps: the sensor reads a growing x
    sup = Supervisor(2e-5, (1e-12, 1e-12), None, 150.0)  # a scale the first reading leaves
    dev = Device(firmware(test_model, short_setup().sensor, short_setup().dac), accept=_source)
    runs = {}
    for version in (1, 2):
        raw = program(u_ff=u, w_ref=u.copy(), feedback=False, controller={}, controller_source={})
        if version == 1:
            raw = {k: v for k, v in raw.items() if k not in ("supervisor", "loop")}
            raw["version"] = 1
        else:
            raw["supervisor"] = __import__("scanctl.runtime.device", fromlist=["x"]).supervisor_params(sup)
        dev.upload(encode(raw))
        dev.start()
        dev.wait()
        runs[version] = dev.recording()["outcome"]
    assert runs[1]["reason"] == "done" and runs[1]["supervisor"] is None and runs[1]["ticks"] == 40
    assert runs[2]["supervisor"]["rule"] == "over-range" and runs[2]["ticks"] < 40

    bad = program(supervisor={"limit_v": 150.0, "full_scale_m": [4e-6, 0.0]})
    old = {**program(version=1), "supervisor": None}
    nan_env = program(supervisor={"limit_v": 150.0, "envelope": {
        "peak_t": np.full((5, 2), np.nan), "band_t": np.ones((5, 2)), "noise_peak_v": [0, 0],
        "noise_band_rms_v": [0, 0], "band_hz": 1e3, "window_s": 5e-4}})
    loop = program(loop={"overrun_policy": "ignore"})
    for raw, field in [(bad, "program.supervisor.full_scale_m"), (old, "program.supervisor"),
                       (nan_env, "program.supervisor.envelope.peak_t"), (loop, "program.loop.overrun_policy"),
                       (program(loop={"max_overruns": -1}), "program.loop.max_overruns")]:
        with pytest.raises(ConfigError) as e:
            dev.upload(encode(raw))
        assert e.value.field == field, (field, e.value)
