"""The device loop's own realtime settings: the program's ``loop`` (the scanner's overrun policy
and limits, scheduling) is what the device's loop runs with, seen in what the device reports."""

from __future__ import annotations

import numpy as np
import pytest
from test_device import program, short_setup

from plant_sim.sil.device import Device, encode
from scanctl.runtime.device import _source, firmware

N = 200
# A 10 ns period: shorter than one reading of the clock, so no tick of any loop keeps it; once the
# first tick is late the deadlines t0 + n Ts recede faster than the loop runs, every later tick
# is late by more than a period, and the late ticks come in one unbroken run. What the policy
# counts is then exact, whatever the machine's load: the test counts ticks, not times.
TS = 1e-8


@pytest.fixture(scope="module")
def device(test_model):
    s = short_setup()
    return Device(firmware(test_model, s.sensor, s.dac), accept=_source)


def run(dev: Device, version: int = 2, **loop) -> dict:
    u = np.zeros((N, 2))
    raw = program(Ts=TS, u_ff=u, w_ref=u.copy(), feedback=False, controller={}, controller_source={},
                  clock="realtime", n_ramp=5, loop=loop)
    if version == 1:
        raw = {k: v for k, v in raw.items() if k not in ("supervisor", "loop")}
        raw["version"] = 1
    dev.upload(encode(raw))
    dev.start()
    dev.wait()
    return dev.recording()["outcome"]


def test_the_devices_loop_keeps_the_programs_overrun_policy(device):
    cont = run(device, overrun_policy="continue")
    assert cont["reason"] == "done" and cont["state"] == "stopped" and cont["ticks"] == N
    assert cont["overruns"] >= N - 2, cont  # all late but the first (or two): counted, not faulted
    total = run(device, max_overruns=7, max_consecutive_overruns=10**6)
    assert total["state"] == "faulted" and "overrun policy" in total["error"]
    assert total["overruns"] == 8, total  # past 7 late ticks in all
    in_a_row = run(device, max_overruns=10**6, max_consecutive_overruns=2)
    assert in_a_row["state"] == "faulted" and in_a_row["overruns"] == 3, in_a_row  # past 2 in a row
    v1 = run(device, version=1)  # no loop field: the loop section's defaults (3 in a row)
    assert v1["state"] == "faulted" and v1["overruns"] == 4, v1


def test_the_devices_loop_is_pinned_where_the_program_says(device):
    import os

    cpu = max(os.sched_getaffinity(0))
    out = run(device, overrun_policy="continue", cpu=cpu)
    assert out["sched"]["cpu"] == cpu, out["sched"]  # the device's loop thread ran on it
    assert run(device, overrun_policy="continue")["sched"]["cpu"] is None
