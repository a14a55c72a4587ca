"""The host's stop reaches the device's loop at the request (no thread of the device's polling
for it): cancelled or interrupted, the loop stops between ticks and ramps to 0 V."""

from __future__ import annotations

import numpy as np
import pytest
from test_device import program, short_setup

from plant_sim.sil.device import Device, encode
from scanctl.runtime.device import _source, firmware

N = 100_000  # lockstep ticks: long enough that a stop asked at its first progress mark (5 %) lands


@pytest.mark.parametrize("how", ["cancel", "interrupt"])
def test_a_stop_reaches_the_devices_loop_and_it_ramps(test_model, how):
    s = short_setup()
    dev = Device(firmware(test_model, s.sensor, s.dac), accept=_source)
    u = np.zeros((N, 2))
    u[:, 1] = 1.0  # a held 1 V: the ramp has something to bring down
    dev.upload(encode(program(u_ff=u, w_ref=np.zeros((N, 2)), feedback=False, controller={},
                              controller_source={}, n_ramp=10)))
    dev.start()
    while dev.status()["state"] == "running" and dev.status()["n"] == 0:
        dev.wait(1e-3)  # until the loop has published its first progress mark
    getattr(dev, how)()
    dev.wait()
    r = dev.recording()
    o = r["outcome"]
    assert o["reason"] == ("cancelled" if how == "cancel" else "interrupted"), o
    assert 0 < o["ticks"] < N
    assert r["u"][o["ticks"] - 1, 1] == 1.0 and r["u"][-1].tolist() == [0.0, 0.0]  # ramped from 1 V to 0
