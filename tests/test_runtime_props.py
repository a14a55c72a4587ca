"""Property: whatever the job, the mode and the gains, no voltage beyond the range reaches the
plant, and every run ends at 0 V there.

The examples are made to reach the limits: each job is planned for the SIL scanner's ±150 V
amplifier, then run on the same scanner with a smaller range (a fraction of what the table and
the loop need: a table planned for another amplifier, a loop pushing past its feedforward), so
the loop is driven into its limit on both axes and both signs. What is checked is what the
in-process plant *received* (its chain's input, after the driver), not what the driver returns.
Seeded (``derandomize``): the same examples every run.
"""

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st
from test_safety import Spy

from plant_sim.cache import model_from
from plant_sim.schema import ConfigError
from scanctl.config.job import parse_job
from scanctl.config.scanner import load_scanner
from scanctl.feedback.design import controller_for
from scanctl.planning.planner import model_hash
from scanctl.runtime.run import Run, plan_job, setup

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
SCANNER = load_scanner(CONFIGS / "scanner-sil.yaml")
RATE = 50e3
EXAMPLES = 12


@pytest.fixture(scope="module")
def stable_controller(model_cache):
    """The auto design of a short 50 kHz raster on the design model (a stable PI + resonators +
    shaping loop); the examples scale its gains (the loop check refuses what is unstable)."""
    job = parse_job({"scan": {"range": [10e-6, 10e-6], "lines": 2, "fast_axis_hz": 250, "transition_s": 5e-4},
                     "control": {"mode": "2dof", "rate_hz": RATE}})
    s = setup(job, SCANNER)
    table, _ = plan_job(s)
    loop_model = s.design.with_input_gain(s.dac.amp_gain)
    ctrl, _ = controller_for(SCANNER.controller, loop_model, 1 / RATE, table, "2dof", model_hash(s.design),
                             s.dac.amp_gain)
    return ctrl


def scaled(ctrl, k: float):
    return replace(ctrl, kp=ctrl.kp * k, ki=ctrl.ki * k,
                   terms=tuple(replace(t, gain=t.gain * k) for t in ctrl.terms))


def test_outputs_never_exceed_the_range_and_most_examples_clamp(stable_controller):
    plant = model_from(SCANNER.plant_model_path)
    seen: list[dict] = []

    def execute(s, table, driver_factory):  # the line below keeps its text: hypothesis derives the
        return Run(s, driver_factory).run(table)  # derandomized examples from the test's source

    # no shrinking: a failing example is reported as drawn (shrinking runs jobs for minutes)
    @settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None,
              phases=[Phase.explicit, Phase.generate], suppress_health_check=[HealthCheck.too_slow])
    @given(rng=st.tuples(st.floats(5e-6, 30e-6), st.floats(5e-6, 30e-6)),
           lines=st.integers(2, 3), fast=st.floats(100, 400), trans_frac=st.floats(0.1, 0.4),
           mode=st.sampled_from(["feedback", "2dof", "2dof", "feedback", "feedforward", "uncompensated"]),
           frac=st.floats(0.3, 0.95), gain=st.floats(0.5, 1.0))
    def example(rng, lines, fast, trans_frac, mode, frac, gain):
        job = parse_job({"scan": {"range": list(rng), "lines": lines, "fast_axis_hz": fast,
                                  "transition_s": trans_frac * 0.5 / fast},
                         "control": {"mode": mode, "rate_hz": RATE}})
        try:
            table, _ = plan_job(setup(job, SCANNER))  # for the ±150 V amplifier
        except ConfigError as exc:
            assert exc.field.startswith("scan"), exc
            seen.append({"refused": exc.field})
            return
        need = max(np.abs(table.u_unc).max(), np.abs(table.u_ff).max())
        limit = float(frac * need)  # the range the run gets: a fraction of what the scan needs
        sc = replace(SCANNER, limit_v=limit, controller=scaled(stable_controller, gain))
        drivers: list[Spy] = []

        def factory(s, Ts):
            drivers.append(Spy(plant, Ts, s.scanner.command_limit_v, s.sensor, s.dac))
            return drivers[-1]

        try:
            m = execute(setup(job, sc), table, driver_factory=factory)
        except ConfigError as exc:  # refused before any voltage: the scaled loop is unstable
            assert exc.field == "controller" and not drivers, exc
            seen.append({"refused": exc.field})
            return
        got = np.array([(ux, uy) for _, ux, uy in drivers[0].applied])  # what the plant received
        assert np.abs(got).max() <= limit, (np.abs(got).max(), limit)
        assert tuple(got[-1]) == (0.0, 0.0) and m["final_command_v"] == [0.0, 0.0]
        at = np.abs(got) >= limit * (1 - 1e-9)  # samples the plant got at the limit
        seen.append({"mode": mode, "clamps": m["clamps"], "saturated": m["saturated"],
                     "reached": {(ax, sgn) for ax in range(2) for sgn in (-1, 1)
                                 if np.any(at[:, ax] & (np.sign(got[:, ax]) == sgn))}})

    example()
    ran = [e for e in seen if "refused" not in e]
    print(f"{len(seen)} examples, {len(ran)} ran; clamps: {[e.get('clamps') for e in seen]}")
    assert len(ran) >= 0.8 * len(seen)  # the examples run (refusals are few, and checked above)
    # most runs clamp in the driver (the loop pushing past the range), and report it
    clamped = [e for e in ran if e["clamps"] > 0]
    assert len(clamped) >= 0.6 * len(ran), [e["clamps"] for e in ran]
    assert all(e["saturated"] for e in clamped)
    # the plant got the limit itself, on both axes and both signs, across the examples
    assert set().union(*(e["reached"] for e in ran)) == {(0, -1), (0, 1), (1, -1), (1, 1)}
