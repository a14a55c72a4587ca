"""SIL wire format and the plant's protocol logic, without processes (plant_sim.sil.wire, PlantCore)."""

import json
import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.sim import SimDriver
from plant_sim.chain import DacSettings, PlantChain, SensorSettings
from plant_sim.schema import ConfigError
from plant_sim.sil.server import PlantCore, ServeOptions
from plant_sim.sil.wire import (
    COMMAND,
    Status,
    WireError,
    decode_command,
    decode_ctl,
    decode_reply,
    encode_command,
    encode_error,
    encode_measurement,
    plant_keys,
)

SENSOR = SensorSettings(noise_m=3e-9, adc_bits=18, adc_range_m=50e-6, seed=11)
DAC = DacSettings(bits=16, amp_gain=1.0)
OPTS = ServeOptions(Ts=2e-5, limit_v=150.0, sensor=SENSOR, dac=DAC)


def test_messages_round_trip_bit_exact():
    for x in (0.0, -0.0, 1e-300, -149.99999999999997, 5e-324, 1.0 / 3.0):
        b = encode_command(7, 2**40, x, -x)
        assert len(b) == COMMAND.size == 32
        e, t, ux, uy = decode_command(b)
        assert (e, t) == (7, 2**40) and struct.pack("<d", ux) == struct.pack("<d", x) and uy == -x
        r = decode_reply(encode_measurement(7, 3, x, 2 * x))
        assert r.code == 0 and (r.epoch, r.tick, r.wx, r.wy) == (7, 3, x, 2 * x)
    r = decode_reply(encode_error(Status.STALE_TICK, "tick 3 is stale: " + "é" * 300, 9, 3))
    assert (r.code, r.epoch, r.tick) == (Status.STALE_TICK, 9, 3) and r.text.startswith("tick 3 is stale")
    # cut to 240 bytes at a character boundary (17 + 2k bytes: the 240th would split an é)
    assert r.text.endswith("é") and len(r.text.encode()) == 239


@pytest.mark.parametrize("buf, code", [
    (b"", Status.BAD_LENGTH),
    (encode_command(1, 2, 0.0, 0.0)[:31], Status.BAD_LENGTH),
    (encode_command(1, 2, 0.0, 0.0) + b"\0", Status.BAD_LENGTH),
    (b"XX" + encode_command(1, 2, 0.0, 0.0)[2:], Status.BAD_MAGIC),
    (encode_command(1, 2, 0.0, 0.0)[:2] + b"\x09" + encode_command(1, 2, 0.0, 0.0)[3:], Status.BAD_VERSION),
    (encode_measurement(1, 2, 0.0, 0.0), Status.BAD_KIND),
    (encode_command(1, 2, math.nan, 0.0), Status.NON_FINITE),
    (encode_command(1, 2, 0.0, -math.inf), Status.NON_FINITE),
])
def test_malformed_commands_are_named(buf, code):
    with pytest.raises(WireError) as e:
        decode_command(buf)
    assert e.value.code == code and e.value.reason
    if code is Status.BAD_LENGTH and len(buf) >= 16:
        assert (e.value.epoch, e.value.tick) == (1, 2)  # echoed, so the sender knows it was theirs


def test_plant_names_and_control_requests_are_validated():
    assert plant_keys("tube0").cmd == "scanctl/plant/tube0/cmd"
    for bad in ("", "a/b", "tube*", "**", "x" * 65, 3):
        with pytest.raises(ConfigError, match="plant name"):
            plant_keys(bad)
    assert decode_ctl(b'{"op": "reset", "Ts": 2e-5, "seed": 3, "ticks": 10}') == \
        {"op": "reset", "Ts": 2e-5, "seed": 3, "ticks": 10}
    for bad, field in ((b"", "ctl"), (b"\xff\xfe", "ctl"), (b"[1]", "ctl"), (b'{"op": "explode"}', "ctl.op"),
                       (b'{"op": "reset", "Ts": -1}', "ctl.Ts"), (b'{"op": "status", "Ts": 1e-3}', "ctl.Ts"),
                       (b'{"op": "reset", "clock": "sundial"}', "ctl.clock")):
        with pytest.raises(ConfigError) as e:
            decode_ctl(bad)
        assert e.value.field == field


def core(test_model, **kw):
    c = PlantCore(test_model, ServeOptions(**{**OPTS.__dict__, **kw}))
    return c, json.loads(c.control(json.dumps({"op": "reset", "seed": 11, "ticks": 50}).encode())[1])


def test_lockstep_core_gives_the_sim_driver_numbers(test_model):
    """The served plant and the in-process one run one PlantChain: the same bits, tick by tick."""
    c, rep = core(test_model)
    sim = SimDriver(test_model, 2e-5, 150.0, SENSOR, DAC)
    sim.prepare(50)
    sim.open()
    assert rep["w"] == list(sim.read(0))
    rng = np.random.default_rng(0)
    for n in range(50):
        ux, uy = rng.uniform(-150, 150, 2)
        r = decode_reply(c.command(encode_command(rep["epoch"], n, ux, uy)))
        sim.write(n, ux, uy)
        assert r.code == 0 and r.tick == n + 1 and (r.wx, r.wy) == sim.read(n + 1)


def test_refused_commands_change_nothing(test_model):
    c, rep = core(test_model)
    ep = rep["epoch"]
    ok = [c.command(encode_command(ep, n, 10.0, -5.0)) for n in range(2)]
    assert all(decode_reply(b).code == 0 for b in ok)
    cases = {
        Status.OUT_OF_RANGE: encode_command(ep, 2, 150.0 + 1e-9, 0.0),
        Status.WRONG_EPOCH: encode_command(ep + 1, 2, 1.0, 1.0),
        Status.DUPLICATE_TICK: encode_command(ep, 1, 1.0, 1.0),
        Status.STALE_TICK: encode_command(ep, 0, 1.0, 1.0),
        Status.SKIPPED_TICK: encode_command(ep, 5, 1.0, 1.0),
        Status.NON_FINITE: encode_command(ep, 2, math.inf, 1.0),
        Status.BAD_MAGIC: bytes(32),
    }
    for code, buf in cases.items():
        r = decode_reply(c.command(buf))
        assert r.code == code and r.text, code
    assert c.chain.tick == 2 and c.errors == len(cases) and c.commands == 2
    # the next good command gives what a plant that never saw the bad ones gives
    ref, _ = core(test_model)
    for n in range(2):
        ref.command(encode_command(ref.epoch, n, 10.0, -5.0))
    a = decode_reply(c.command(encode_command(ep, 2, 3.0, 4.0)))
    b = decode_reply(ref.command(encode_command(ref.epoch, 2, 3.0, 4.0)))
    assert (a.tick, a.wx, a.wy) == (b.tick, b.wx, b.wy)


def test_commands_before_a_reset_are_refused(test_model):
    c = PlantCore(test_model, OPTS)
    assert decode_reply(c.command(encode_command(0, 0, 1.0, 1.0))).code == Status.NOT_RESET
    ok, body = c.control(b'{"op": "reset", "clock": "realtime"}')
    assert not ok and json.loads(body)["field"] == "ctl.clock"  # a lockstep plant says what it is


def test_realtime_core_holds_only_a_newer_tick(test_model):
    """Realtime: the plant holds the last accepted command. A command repeating that tick (a
    duplicate: a retransmission, or a second client on the same epoch) or an older one is
    refused and changes nothing: the voltage held stays the one of the first."""
    c, rep = core(test_model, clock="realtime")
    ep = rep["epoch"]
    assert c.command(encode_command(ep, 0, 10.0, -5.0)) is None  # accepted: realtime has no reply
    assert c.command(encode_command(ep, 1, 20.0, -6.0)) is None
    for tick, code in ((1, Status.DUPLICATE_TICK), (0, Status.STALE_TICK)):
        r = decode_reply(c.command(encode_command(ep, tick, 140.0, 140.0)))
        assert r.code == code and r.tick == tick and r.text, (tick, r)
        assert c.held == (20.0, -6.0) and c.commands == 2
    assert c.command(encode_command(ep, 5, 1.0, 2.0)) is None  # later ticks may skip: held
    assert c.held == (1.0, 2.0) and c.commands == 3 and c.errors == 2


@pytest.fixture(scope="module")
def served(test_model):
    c = PlantCore(test_model, OPTS)
    c.reset(ticks=0)
    return c


@settings(max_examples=300, deadline=None)
@given(buf=st.binary(max_size=64), ux=st.floats(allow_nan=True, allow_infinity=True), tick=st.integers(-5, 5))
def test_no_message_applies_a_voltage_beyond_the_range(served, buf, ux, tick):
    """Whatever arrives (bytes, or a well-formed command with any float), a voltage beyond
    ±limit is never applied and a refused message leaves the tick where it was."""
    for msg in (buf, encode_command(served.epoch, tick, ux, 0.0)):
        t0 = served.chain.tick
        r = decode_reply(served.command(msg))
        if r.code == 0:
            assert msg is not buf and abs(ux) <= served.limit_v and tick == t0
            assert served.chain.tick == t0 + 1
        else:
            assert served.chain.tick == t0


def test_sensor_noise_and_converters_match_sim(test_model):
    """PlantChain.prepare draws the SimDriver's noise table: same seed, same rows."""
    a = PlantChain(test_model, 2e-5, 150.0, SENSOR, DAC)
    a.prepare(20)
    s = SimDriver(test_model, 2e-5, 150.0, SENSOR, DAC)
    s.prepare(20)
    s.open()
    a.reset()
    assert a.measure(0) == s.read(0)
    lsb = 2 * SENSOR.adc_range_m / 2**SENSOR.adc_bits
    w = a.measure(0)
    assert all(abs(v / lsb - round(v / lsb)) < 1e-9 for v in w) and any(v != 0 for v in w)
