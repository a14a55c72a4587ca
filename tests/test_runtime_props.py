"""Property: whatever the job and gains, no voltage beyond the range reaches the tube."""

from dataclasses import replace
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from plant_sim.schema import ConfigError
from scanctl.config.job import parse_job
from scanctl.config.scanner import load_scanner
from scanctl.feedback.laws import parse_controller
from scanctl.runtime.run import run_job, setup

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
SCANNER = load_scanner(CONFIGS / "scanner-sil.yaml")
G0 = 1.93e-7  # static gain of the design model, m/V (tests/test_fe_model.py holds it)


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    rng=st.tuples(st.floats(1e-6, 30e-6), st.floats(1e-6, 30e-6)),
    lines=st.integers(2, 3),
    fast=st.floats(100, 400),
    trans_frac=st.floats(0.1, 0.5),
    mode=st.sampled_from(["uncompensated", "feedforward", "feedback", "2dof"]),
    limit=st.floats(5.0, 150.0),
    kp=st.floats(0, 0.1), ki=st.floats(0, 80), ppf=st.floats(0, 1.2),
    notch=st.one_of(st.just(0.0), st.floats(3000.0, 24000.0)),
)
def test_outputs_never_exceed_the_range(rng, lines, fast, trans_frac, mode, limit, kp, ki, ppf, notch):
    job = parse_job({
        "scan": {"range": list(rng), "lines": lines, "fast_axis_hz": fast,
                 "transition_s": trans_frac * 0.5 / fast},
        "control": {"mode": mode, "rate_hz": 50000},
    })
    controller = parse_controller({"kp": kp / G0, "ki": ki / G0, "damping": "ppf",
                                   "ppf": {"gain": ppf / G0, "freq_hz": 1100.0, "zeta": 0.5},
                                   "notch": {"freq_hz": notch, "zeta_zero": 0.05, "zeta_pole": 1.0}})
    sc = replace(SCANNER, limit_v=limit, controller=controller)
    loops = []
    try:
        m = run_job(setup(job, sc), on_loop=loops.append)
    except ConfigError as exc:
        # refused before any voltage was written: an infeasible plan or an unstable loop
        assert exc.field in ("controller", "scan.range", "scan.transition_s", "scan.fast_axis_hz") \
            or exc.field.startswith("scan"), exc
        assert not loops
        return
    u = loops[0].rec.u[: loops[0].rec.n]
    assert np.abs(u).max() <= limit
    assert m["final_command_v"] == [0.0, 0.0]
