"""The planner against an independent simulation of the design model (exact ZOH, all modes).

The planner's requirements, each with its bound derived or explained where it is asserted.
The paper raster is 20 µm × 20 µm, so the 0.1 % RMS bound is 20 nm on each axis.
"""

from __future__ import annotations

import copy
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from numpy.polynomial import polynomial as P

from plant_sim.modal import ModalModel
from plant_sim.schema import ConfigError
from plant_sim.zoh import simulate
from scanctl import cli
from scanctl.config.job import load_job, parse_job
from scanctl.config.scanner import load_scanner
from scanctl.planning.flatness import axis_subsystem
from scanctl.planning.planner import axis_plan, plan, step_voltage
from scanctl.planning.smoothstep import make_step
from scanctl.planning.table import FeedforwardTable, load_table

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
PAPER = CONFIGS / "jobs" / "paper-raster.yaml"
RMS_FRACTION = 1e-3  # required: RMS error over active samples <= 0.1 % of the scan range
RESIDUAL_FRACTION = 1e-3  # required: residual vibration after each x step <= 1e-3 of the step


@pytest.fixture(scope="module")
def scanner():
    return load_scanner(CONFIGS / "scanner-nominal.yaml")


@pytest.fixture(scope="module")
def model(scanner):
    m = scanner.design_model()
    assert m.n_modes == 12  # the full design model, not a truncation
    return m


@pytest.fixture(scope="module")
def paper_job():
    return load_job(PAPER)


@pytest.fixture(scope="module")
def paper_table(paper_job, scanner, model):
    return plan(paper_job, scanner, model)


def variant(job, **changes):
    """The job with ``section.key=value`` changes (e.g. ``planner__modes=4``)."""
    d = copy.deepcopy(job.to_dict())
    for k, v in changes.items():
        sec, key = k.split("__")
        d[sec][key] = v
    return parse_job(d)


def errors(tab: FeedforwardTable, model: ModalModel, u: np.ndarray | None = None) -> np.ndarray:
    """Simulated output minus the desired raster over active samples, (n_active, 2)."""
    w = simulate(model, tab.u_ff if u is None else u, tab.Ts)
    return (w - tab.w_des)[tab.active]


def rms(e: np.ndarray) -> np.ndarray:
    return np.sqrt(np.mean(e**2, axis=0))


def step_residuals(tab: FeedforwardTable, model: ModalModel) -> np.ndarray:
    """Max |w_x - x_i| over the active part of each line i >= 1, over the step Δx."""
    w = simulate(model, tab.u_ff, tab.Ts)[:, 0]
    xs = np.array(tab.meta["x_positions_m"])
    dx = xs[1] - xs[0]
    return np.array([np.abs(w[tab.active & (tab.line == i)] - xs[i]).max() / dx
                     for i in range(1, xs.size)])


# --- the table --------------------------------------------------------------------------

def test_table_contract(paper_table, paper_job, tmp_path):
    tab = paper_table
    n = tab.samples
    assert tab.t.shape == (n,) and np.allclose(tab.t, np.arange(n) / 50000.0, rtol=0, atol=1e-15)
    for name in ("u_ff", "w_ref", "w_des", "u_unc"):
        assert getattr(tab, name).shape == (n, 2)
    assert tab.active.dtype == bool and np.issubdtype(tab.line.dtype, np.integer)
    assert set(np.unique(tab.line)) == set(range(-1, 16))
    assert np.all(tab.line[tab.active] >= 0)
    assert tab.job_hash == paper_job.hash() and len(tab.model_hash) == 16
    # starts and ends at rest: u = 0, w = 0 (approach from and return to rest)
    assert np.abs(tab.u_ff[[0, -1]]).max() < 1e-9 and np.abs(tab.w_ref[[0, -1]]).max() < 1e-15
    # per line: 2 ms minus one 0.5 ms transition = 1.5 ms of 20 µs samples, 75 or 76 of them
    assert all(75 <= np.count_nonzero(tab.active & (tab.line == i)) <= 76 for i in range(16))
    for key in ("transition_s", "warnings", "planner", "u_peak_v", "u_unc_peak_v", "approach_s"):
        assert key in tab.meta
    path = tab.save(tmp_path / "t.npz")
    back = load_table(path)
    for name in ("t", "u_ff", "w_ref", "w_des", "u_unc", "active", "line"):
        assert np.array_equal(getattr(back, name), getattr(tab, name)), name
    assert (back.rate_hz, back.job_hash, back.model_hash) == (tab.rate_hz, tab.job_hash, tab.model_hash)
    assert back.meta == json.loads(json.dumps(tab.meta))
    assert not list(tmp_path.glob(".*tmp"))  # atomic write leaves no temp file


def test_table_load_errors(paper_table, tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_table(tmp_path / "none.npz")
    path = paper_table.save(tmp_path / "t.npz")
    with np.load(path) as z:
        data = dict(z)
    data.pop("w_ref")
    np.savez(tmp_path / "missing.npz", **data)
    with pytest.raises(ConfigError) as exc:
        load_table(tmp_path / "missing.npz")
    assert exc.value.field.endswith(":w_ref")
    with np.load(path) as z:
        data = dict(z)
    data["u_ff"] = data["u_ff"][:-1]
    np.savez(tmp_path / "short.npz", **data)
    with pytest.raises(ConfigError) as exc:
        load_table(tmp_path / "short.npz")
    assert exc.value.field.endswith(":u_ff") and "shape" in exc.value.reason
    with pytest.raises(ConfigError):
        dataclasses.replace(paper_table, active=paper_table.active.astype(int))


# --- the subsystem (eq. 11-13) ------------------------------------------------------------

def test_subsystem_and_parameterisation(model):
    sub = axis_subsystem(model, "x", 3, damped=False)
    assert sub.modes.tolist() == model.modes_of("x")[:3].tolist()
    assert sub.omega == pytest.approx(model.omega_rad_s[model.modes_of("x")[:3]])
    # D_u has its roots at ±jω_k (undamped): the inverse cancels exactly the retained poles
    assert np.sort(np.abs(P.polyroots(sub.d_u()).imag)) == pytest.approx(
        np.repeat(np.sort(sub.omega), 2), rel=1e-9)
    assert sub.n_w()[0] == pytest.approx(sub.static_gain, rel=1e-12)
    # eq. (12) solves eq. (11): (s² + 2ζω s + ω²) x_k(s) = b_k D_u(s), for the damped design
    sub = axis_subsystem(model, "x", 3, damped=True)
    for k in range(3):
        xk = np.array([sub.b[k] / sub.omega[k] ** 2])
        for j in range(3):
            if j != k:
                xk = P.polymul(xk, sub.factor(j))
        lhs = P.polymul([sub.omega[k] ** 2, 2 * sub.zeta[k] * sub.omega[k], 1.0], xk)
        assert lhs == pytest.approx(sub.b[k] * sub.d_u(), rel=1e-12)
    # the truncation's static share: ~0.3 % of the 12-mode gain (measured)
    assert 0 < sub.residual_gain / sub.static_gain_full < 0.01


def test_subsystem_refusals(model):
    with pytest.raises(ConfigError) as exc:  # the design model has 4 x modes
        axis_subsystem(model, "x", 5)
    assert exc.value.field == "planner.modes" and "4 mode(s) that u_x excites" in exc.value.reason
    b = model.b.copy()
    x_modes = model.modes_of("x")
    b[x_modes[1], 0] = 0.0  # second x mode not excited: it leaves the subsystem
    broken = dataclasses.replace(model, b=b)
    np.testing.assert_array_equal(axis_subsystem(broken, "x", 3).modes, x_modes[[0, 2, 3]])
    with pytest.raises(ConfigError, match="3 mode"):
        axis_subsystem(broken, "x", 4)
    c = model.c.copy()
    c[0, x_modes[0]] = 0.0  # first x mode not observed: likewise
    assert axis_subsystem(dataclasses.replace(model, c=c), "x", 1).modes[0] == x_modes[1]
    # the tags do not matter: the same subsystem when every mode is tagged xy
    coupled = dataclasses.replace(model, axis=tuple("xy" for _ in model.axis))
    np.testing.assert_array_equal(axis_subsystem(coupled, "x", 3).modes, x_modes[:3])


# --- tracking on the design model -----------------------------------------------------------

def test_feedforward_tracks_the_design_model(paper_table, paper_job, model):
    e = rms(errors(paper_table, model))
    e_unc = rms(errors(paper_table, model, paper_table.u_unc))
    bound = RMS_FRACTION * np.array(paper_job.scan.range)
    print(f"RMS error feedforward {e * 1e9} nm, uncompensated {e_unc * 1e9} nm, "
          f"ratio {e_unc / e}")
    assert np.all(e <= bound)
    assert np.all(e_unc >= 20 * e)  # required: the baseline at least 20x worse


def test_reference_equals_desired_on_active_samples(paper_table):
    """w_ref = w_des exactly (to rounding) where pixels are taken: the κ ż term of the damped
    design and the residual-mode correction keep the model-consistent reference on the raster."""
    d = np.abs(paper_table.w_ref - paper_table.w_des)[paper_table.active]
    assert d.max() <= 1e-9 * 20e-6


def test_residual_vibration_after_each_x_step(paper_table, model):
    r = step_residuals(paper_table, model)
    print(f"residual after x steps / step: max {r.max():.2e}, mean {r.mean():.2e}")
    assert r.max() <= RESIDUAL_FRACTION


def test_gevrey_sigma_1_is_sampling_limited_not_planner_limited(paper_job, scanner, model):
    """σ = 1 at 50 kHz leaves a residual ~2.5e-3 of the step (printed, above the 1e-3 bound):
    the Gevrey-1 spectrum, amplified by D_u(jω), still carries energy at the alias frequencies
    ωs ± ω_k of the 50 kHz ZOH, and at the 25.4 kHz x mode the m = 3 plan leaves out (both
    ω·T ≫ 1). With every x mode retained and a 200 kHz grid the aliases move 4x further out
    and the residual drops by more than 100x (measured ~400x) to 10x inside the requirement:
    the error is sampling and truncation, not the planner. The paper job uses σ = 1.5."""
    j50 = variant(paper_job, planner__sigma=1.0)
    r50 = step_residuals(plan(j50, scanner, model), model).max()
    j200 = variant(j50, control__rate_hz=200000, planner__modes=4)
    t200 = plan(j200, scanner, model)
    r200 = step_residuals(t200, model).max()
    e200 = rms(errors(t200, model))
    print(f"sigma=1: residual/step {r50:.2e} at 50 kHz (m=3), {r200:.2e} at 200 kHz (m=4); "
          f"RMS at 200 kHz {e200 * 1e9} nm")
    assert r200 <= min(1e-2 * r50, 0.1 * RESIDUAL_FRACTION)
    assert np.all(e200 <= 1e-6 * 20e-6)


def test_damped_design_both_ways(paper_job, scanner, model):
    """The design model has ζ = 0.5 %: the damped design is on by default and meets the
    bound; the undamped design on the same model lags on the y ramps by the predicted
    ``v Σ_k 2ζ_k c_k b_k/ω_k³ / G`` (the steady ramp response of each damped mode), tens of
    nm, plus the ringing each reversal leaves when that lag flips sign. The lag is the constant
    of a least-squares fit ``-lag·dir + Σ_k (A_k cos ω_k t + B_k sin ω_k t)`` over the y modes
    on each line; the undamped design on an undamped model meets the bounds again."""
    on = plan(paper_job, scanner, model)
    assert on.meta["planner"]["damped"] is True
    off = plan(variant(paper_job, planner__damped=False), scanner, model)
    assert off.meta["planner"]["damped"] is False
    i = model.modes_of("y")
    c, b, w, z = model.c[1, i], model.b[i, 1], model.omega_rad_s[i], model.zeta[i]
    v = paper_job.scan.range[1] / paper_job.scan.line_s
    lag = v * np.sum(2 * z * c * b / w**3) / model.static_gain()[1, 1]
    e_off = errors(off, model)[:, 1]
    direction = np.sign(np.gradient(off.w_des[:, 1]))[off.active]
    t, line = off.t[off.active], off.line[off.active]
    cols = [-direction]
    for i in np.unique(line):  # free ringing amplitudes per line and mode
        sel = (line == i).astype(float)
        for wk in w:
            cols += [sel * np.cos(wk * t), sel * np.sin(wk * t)]
    coef = np.linalg.lstsq(np.column_stack(cols), e_off, rcond=None)[0]
    measured = coef[0]
    print(f"undamped design on damped model: y lag {measured * 1e9:.2f} nm, "
          f"predicted {lag * 1e9:.2f} nm, RMS {rms(e_off) * 1e9:.1f} nm; damped design RMS "
          f"{rms(errors(on, model)) * 1e9} nm")
    assert measured == pytest.approx(lag, rel=0.02)  # 2 %: what the sampled fit resolves
    assert lag > 10e-9  # "tens of nm": this is what the damped design removes
    assert np.all(rms(errors(on, model)) <= RMS_FRACTION * 20e-6)
    assert rms(errors(on, model))[1] < 0.05 * lag
    undamped = model.with_damping(0.0)
    t0 = plan(paper_job, scanner, undamped)
    assert t0.meta["planner"]["damped"] is False  # auto: no damping in the model
    assert np.all(rms(errors(t0, undamped)) <= RMS_FRACTION * 20e-6)
    assert step_residuals(t0, undamped).max() <= RESIDUAL_FRACTION


def test_polynomial_step_meets_the_bounds(paper_job, scanner, model):
    tab = plan(variant(paper_job, planner__step="polynomial"), scanner, model)
    assert np.all(rms(errors(tab, model)) <= RMS_FRACTION * 20e-6)
    assert step_residuals(tab, model).max() <= RESIDUAL_FRACTION


def test_residual_mode_correction(paper_job, scanner, model):
    """Without the quasi-static correction w_ref is the truncated model's output, N(d/dt) y*:
    at rest it is short of the desired raster by exactly the lost static share G_m/G_full;
    the rest values (from the full static gain, paper §3.2) still put the plant on target."""
    tab = plan(variant(paper_job, planner__residual=False), scanner, model)
    sub = axis_subsystem(model, "x", 3)
    ratio = sub.static_gain / sub.static_gain_full
    rest = tab.active
    assert tab.w_ref[rest, 0] == pytest.approx(ratio * tab.w_des[rest, 0], abs=1e-15)
    assert np.all(rms(errors(tab, model)) <= RMS_FRACTION * 20e-6)


# --- convergence in m --------------------------------------------------------------------------

def test_modes_3_to_4_and_why_not_5(paper_job, scanner, model):
    """m = 3 -> 5 is asked for. The design model has only 4 x (and 4 y) modes: m = 5 is
    refused with that reason. 3 -> 4 adds the 25.4 kHz mode (ω·T = 80 ≫ 1), above the 25 kHz
    Nyquist frequency of the 50 kHz grid (ω·Ts = 3.2 > π): its factor 1 + s²/ω4² changes u_ff
    by far less than 2 % of the peak, the x error by < 10 %; the y errors of both plans are
    sub-0.1 nm (1e-5 of the range, 200x inside the requirement), where the change is set by
    the aliasing of that mode, printed here."""
    t3 = plan(paper_job, scanner, model)
    t4 = plan(variant(paper_job, planner__modes=4), scanner, model)
    du = np.abs(t4.u_ff - t3.u_ff).max(axis=0) / np.abs(t3.u_ff).max(axis=0)
    e3, e4 = rms(errors(t3, model)), rms(errors(t4, model))
    print(f"m=3->4: u_ff change {du * 100} % of peak; RMS error {e3 * 1e9} -> {e4 * 1e9} nm")
    assert np.all(du < 0.02)
    assert abs(e4[0] - e3[0]) < 0.1 * e3[0]
    assert max(e3[1], e4[1]) < 1e-5 * paper_job.scan.range[1]
    assert any("ω·Ts = 3.19" in w for w in t4.meta["notes"])  # mode 4 flagged
    with pytest.raises(ConfigError) as exc:
        plan(variant(paper_job, planner__modes=5), scanner, model)
    assert exc.value.field == "planner.modes"


def test_peak_voltage_ratio_is_of_the_same_order(paper_table, paper_job, model):
    """Paper Fig. 5: the planned peak is of the order of the uncompensated one. Both reach the
    edge voltage (10 µm / G ≈ 52 V, the uncompensated peak). In a window u = z/G + Σ_{k>=1}
    a_k z^(k) (``axis_plan``) with z inside the range, so |u| <= edge/G + max_τ |Σ_{k>=1} a_k
    z^(k)(τ)|, where z^(k) = Δ Ψ^(k)/T^k for a step Δ (x steps, approach) and 2v Ψ^(k-1)/T^(k-1)
    for a reversal (y). That bound is computed here from the tested steps and polynomials;
    it is below 2x the edge voltage (same order) and the plan stays within it."""
    m = paper_table.meta
    pl = paper_job.planner
    step = make_step(pl.step, pl.sigma, pl.modes)
    D = step.derivatives(np.linspace(0, 1, 20001), 2 * pl.modes + 1)
    T, Ta = m["transition_s"], m["approach_s"]
    moves = {"x": [(20e-6 / 15, T, False), (10e-6, Ta, False)],
             "y": [(2 * m["v_fast_m_per_s"], T, True), (10e-6, Ta, False)]}
    for ax in "xy":
        a = axis_plan(axis_subsystem(model, ax, pl.modes), pl.residual).u_poly
        dyn = 0.0
        for size, dur, velocity in moves[ax]:
            k = np.arange(1, a.size)
            z = (size * D[k - 1] / dur ** (k - 1)[:, None] if velocity
                 else size * D[k] / dur ** k[:, None])
            dyn = max(dyn, np.abs(a[1:] @ z).max())
        ratio = m["u_peak_v"][ax] / m["u_unc_peak_v"][ax]
        bound = 1.0 + dyn / m["u_unc_peak_v"][ax]
        print(f"{ax}: planned / uncompensated peak {ratio:.4f}, derived bound {bound:.3f}")
        assert 1 - 1e-9 <= ratio <= bound < 2.0


# --- limits ---------------------------------------------------------------------------------------

def test_tight_voltage_limit_lengthens_the_transition(paper_job, paper_table, scanner, model):
    peak = max(paper_table.meta["u_peak_v"].values())
    edge = max(paper_table.meta["u_unc_peak_v"].values())
    limit = 0.5 * (peak + edge)  # between the rest voltage at the edge and the planned peak
    tight = dataclasses.replace(scanner, limit_v=limit)
    tab = plan(paper_job, tight, model)
    T = tab.meta["transition_s"]
    print(f"limit {limit:.2f} V: transition {paper_job.scan.transition_s * 1e3} -> {T * 1e3:.3f} ms")
    assert paper_job.scan.transition_s < T < paper_job.scan.line_s
    assert np.abs(tab.u_ff).max() <= limit
    assert any("lengthened" in w for w in tab.meta["warnings"])
    assert np.all(rms(errors(tab, model)) <= RMS_FRACTION * 20e-6)
    slew = 0.8 * max(paper_table.meta["slew_peak_v_per_s"].values())
    tab = plan(paper_job, dataclasses.replace(scanner, slew_v_per_s=slew), model)
    assert tab.meta["transition_s"] > paper_job.scan.transition_s
    assert np.abs(np.diff(tab.u_ff, axis=0)).max() * tab.rate_hz <= slew


def test_impossible_jobs_are_refused_with_numbers(paper_job, scanner, model):
    with pytest.raises(ConfigError) as exc:  # the 10 µm edge needs 51.6 V at 0.1938 µm/V (the full FE gain)
        plan(paper_job, dataclasses.replace(scanner, limit_v=40.0), model)
    assert exc.value.field == "scan.range" and "51.6 V" in exc.value.reason and "±40 V" in exc.value.reason
    ramp = 20e-6 / 2e-3 / model.static_gain()[1, 1]  # 10 mm/s at 0.1932 µm/V = 5.2e4 V/s
    with pytest.raises(ConfigError) as exc:
        plan(paper_job, dataclasses.replace(scanner, slew_v_per_s=4e4), model)
    assert exc.value.field == "scan.fast_axis_hz" and f"{ramp:.3g} V/s" in exc.value.reason
    # two lines: one 20 µm x step of 2·51.7 V. At the longest transition that fits a 2 ms line
    # (2 ms - 2 samples = 1.96 ms) it needs >= 103.5 V / 1.96 ms = 5.3e4 V/s on average and
    # max|Ψ'| > 1 times that at its middle: 6e4 V/s admits the y ramp (5.2e4) but not the step
    two = variant(paper_job, scan__lines=2)
    with pytest.raises(ConfigError) as exc:
        plan(two, dataclasses.replace(scanner, slew_v_per_s=6e4), model)
    assert exc.value.field == "scan.transition_s" and "1.96 ms" in exc.value.reason
    assert "limit 6e+04 V/s" in exc.value.reason


# --- long jobs, warnings -----------------------------------------------------------------------------

def test_long_job_lands_on_its_planned_values(paper_job, scanner, model):
    """512 lines: the y triangle is a sum of 512 velocity steps; with the exact ∫Ψ and closed-form
    window entry values nothing accumulates: the last line is on the raster to 1e-9 relative."""
    job = variant(paper_job, scan__lines=512)
    tab = plan(job, scanner, model)
    last = tab.active & (tab.line == 511)
    assert np.abs(tab.w_ref[last] - tab.w_des[last]).max() <= 1e-9 * 20e-6
    assert tab.w_ref[last, 0] == pytest.approx(10e-6, rel=1e-9)
    assert np.abs(tab.w_ref[-1]).max() <= 1e-9 * 20e-6
    e = errors(tab, model)
    assert np.all(rms(e) <= RMS_FRACTION * 20e-6)


def test_sampling_warnings(paper_job, scanner, model):
    short = plan(variant(paper_job, scan__transition_s=0.3e-3), scanner, model)
    assert any("15.0 samples" in w for w in short.meta["notes"])
    fast = plan(variant(paper_job, control__rate_hz=200000), scanner, model)
    # ω3·Ts = 0.45 at 200 kHz, 100 samples per transition
    assert fast.meta["notes"] == [] == fast.meta["warnings"]
    slow = plan(paper_job, scanner, model)
    assert any("14299 Hz" in w and "ω·Ts = 1.80" in w for w in slow.meta["notes"])


def test_single_step_is_rest_to_rest(model):
    """The building block alone, on the 3-mode subsystem at a fine grid: after the step
    the modes are at rest on the static solution (only the retained modes are simulated)."""
    sub = axis_subsystem(model, "x", 3)
    ap = axis_plan(sub, residual=False)
    rate, T, dx = 1e6, 0.5e-3, 1e-6
    t = np.arange(int(3e-3 * rate)) / rate
    u = step_voltage(ap, make_step("gevrey", 1.0), dx, T, t, 0.5 / rate)
    m3 = ModalModel(sub.omega, np.column_stack([sub.b, 0 * sub.b]),
                    np.vstack([sub.c, 0 * sub.c]), sub.zeta, ("x",) * 3)
    w = simulate(m3, np.column_stack([u, 0 * u]), 1 / rate)[:, 0]
    after = t > T
    target = dx * sub.static_gain / sub.static_gain_full
    # 1 MHz grid: alias terms at ωs ± ω_k are negligible; bound 1e-6 of the step
    assert np.abs(w[after] - target).max() <= 1e-6 * dx
    assert u[-1] == pytest.approx(dx / sub.static_gain_full, rel=1e-12)


# --- CLI ------------------------------------------------------------------------------------------------

def test_cli_plan_json(tmp_path, capsys):
    out = tmp_path / "table.npz"
    rc = cli.main(["plan", str(PAPER), "--scanner", str(CONFIGS / "scanner-nominal.yaml"),
                   "-o", str(out), "--json"])
    assert rc == 0
    s = json.loads(capsys.readouterr().out)
    for key in ("samples", "rate_hz", "duration_s", "transition_s", "u_peak_v", "table_path",
                "u_unc_peak_v", "warnings"):
        assert key in s
    assert set(s["u_peak_v"]) == {"x", "y"}
    assert Path(s["table_path"]) == out.resolve() and load_table(out).samples == s["samples"]


def test_cli_plan_human_and_errors(tmp_path, capsys):
    rc = cli.main(["plan", str(PAPER), "--scanner", str(CONFIGS / "scanner-nominal.yaml"),
                   "-o", str(tmp_path / "t.npz")])
    assert rc == 0
    cap = capsys.readouterr()
    assert "transition 0.5 ms" in cap.out and "uncompensated (ratio" in cap.out
    # the sampling notes of the shipped job (9.5 nm result) are debug notes, not warnings that
    # cry wolf; a plan the planner changed says so
    assert "warning:" not in cap.err
    tight = tmp_path / "tight.yaml"
    tight.write_text(PAPER.read_text().replace("transition_s: 0.5e-3", "transition_s: 0.1e-3"))
    assert cli.main(["plan", str(tight), "--scanner", str(CONFIGS / "scanner-nominal.yaml"),
                     "-o", str(tmp_path / "t2.npz")]) == 0
    assert "warning: transition lengthened from 0.1 ms" in capsys.readouterr().err
    bad = tmp_path / "bad.yaml"
    bad.write_text(PAPER.read_text().replace("lines: 16", "lines: 1"))
    rc = cli.main(["plan", str(bad), "--scanner", str(CONFIGS / "scanner-nominal.yaml"),
                   "-o", str(tmp_path / "b.npz")])
    assert rc == 2
    assert "error: scan.lines: must be >= 2" in capsys.readouterr().err


# ----- scan.range means the image ------------------------------------------------------------

RASTERS = [  # (range x, range y) m, lines, fast axis Hz, transition as a fraction of a line
    ((20e-6, 20e-6), 16, 250.0, 0.25), ((5e-6, 5e-6), 8, 1000.0, 0.2), ((40e-6, 30e-6), 32, 100.0, 0.1),
    ((10e-6, 30e-6), 12, 500.0, 0.4),
]


@pytest.mark.parametrize("rng, lines, fast, frac", RASTERS)
def test_the_range_is_the_imaged_region(rng, lines, fast, frac, scanner, model):
    """By default the constant-velocity samples (where pixels are taken) span exactly the range
    asked on both axes; the y turnarounds lie outside it. With ``range_mode: path`` the range is
    the sharp triangle's and the image is ``1 - T/T_l`` of it on y (the paper's meaning)."""
    job = parse_job({"scan": {"range": list(rng), "lines": lines, "fast_axis_hz": fast,
                              "transition_s": frac * 0.5 / fast},
                     "control": {"mode": "feedforward", "rate_hz": 50000}})
    assert job.scan.range_mode == "image"
    tab = plan(job, scanner, model)
    a = tab.active
    span = tab.w_des[a].max(axis=0) - tab.w_des[a].min(axis=0)
    # the image's edges are samples on the ramp: the first active sample lies up to one sample
    # (v Ts) inside the exact edge
    v = tab.meta["v_fast_m_per_s"]
    np.testing.assert_allclose(span[0], rng[0], rtol=1e-12)
    assert rng[1] - v / tab.rate_hz <= span[1] <= rng[1] * (1 + 1e-12)
    assert tab.meta["active_range_m"]["y"] == pytest.approx(span[1], rel=1e-12)
    assert tab.meta["turnaround_peak_m"] > 0.5 * rng[1] and tab.meta["peak_excursion_m"]["y"] > 0.5 * rng[1]
    T = tab.meta["transition_s"]  # as planned (lengthened if the amplifier asked for it)
    assert v == pytest.approx(rng[1] / (0.5 / fast - T), rel=1e-12)
    path = plan(variant(job, scan__range_mode="path"), scanner, model)
    span_p = path.w_des[path.active].max(axis=0) - path.w_des[path.active].min(axis=0)
    image_p = rng[1] * (1 - 2 * fast * path.meta["transition_s"])
    assert image_p - path.meta["v_fast_m_per_s"] / tab.rate_hz <= span_p[1] <= image_p * (1 + 1e-12)
    assert path.meta["turnaround_peak_m"] < 0.5 * rng[1]


def test_the_paper_raster_keeps_its_path_meaning(paper_table):
    """``configs/jobs/paper-raster.yaml`` asks ``range_mode: path``: 20 µm is the triangle's, the
    0.5 ms reversals leave a 15 µm image and turnarounds at 9.15 µm (the required 9.16 µm, taken
    between samples)."""
    m = paper_table.meta
    assert m["range_mode"] == "path"
    assert m["active_range_m"]["x"] == pytest.approx(20e-6, rel=1e-12)
    assert m["active_range_m"]["y"] == pytest.approx(15e-6, abs=2 * m["v_fast_m_per_s"] / paper_table.rate_hz)
    assert m["turnaround_peak_m"] == pytest.approx(9.16e-6, abs=0.02e-6)


def test_an_image_whose_turnarounds_do_not_fit_is_refused_with_the_numbers(scanner, model):
    """150 V at 0.194 µm/V reach 29 µm from the centre: a 50 µm image passes the edge check (25 µm)
    but its turnarounds need more, whatever the transition."""
    job = parse_job({"scan": {"range": [10e-6, 50e-6], "lines": 4, "fast_axis_hz": 100.0,
                              "transition_s": 1.0e-3},
                     "control": {"mode": "feedforward", "rate_hz": 20000}})
    with pytest.raises(ConfigError) as exc:
        plan(job, scanner, model)
    assert exc.value.field == "scan.range" and "turnarounds" in exc.value.reason
    assert "±150 V" in exc.value.reason and "range_mode: path" in exc.value.reason
    path = plan(variant(job, scan__range_mode="path"), scanner, model)  # the same range as a path fits
    assert path.meta["u_peak_v"]["y"] <= 150.0


# ----- plan on any modal model; coupling-aware feedforward ----------------------------------------

def test_the_planner_plans_on_a_coupled_split_model(test_model, scanner):
    """The test tube's bending pairs lie along the diagonals (every mode tagged xy): the axes
    take the modes they excite and observe by participation, both members of each pair."""
    from scanctl.planning.flatness import axis_subsystem

    assert set(test_model.axis) <= {"xy", "-"}
    for ax in ("x", "y"):
        sub = axis_subsystem(test_model, ax, 4)
        np.testing.assert_allclose(sub.omega / (2 * np.pi), test_model.f_hz[:4], rtol=1e-12)
    tab = plan(variant(load_job(PAPER), planner__modes=4), scanner, test_model)
    assert np.isfinite(tab.u_ff).all()


def test_coupling_aware_feedforward_reaches_the_noise_on_an_oracle(model_cache, capsys):
    """Design model = plant (the test tube, -30 dB coupling): the SISO plan leaves the coupling
    (about 100 / 190 nm); the 2x2 stable inversion tracks to the 0.2 nm sensor noise (required:
    <= 1 nm on both axes)."""
    from scanctl.runtime.run import run_job, setup

    sc = load_scanner(CONFIGS / "scanner-oracle.yaml")
    out = {}
    for coupling in (False, True):
        job = variant(load_job(PAPER), planner__modes=4, planner__coupling=coupling,
                      control__mode="feedforward")
        out[coupling] = run_job(setup(job, sc))["rms_error_m"]
    print(f"oracle feedforward, SISO: {out[False]}; coupling-aware: {out[True]}")
    for ax in ("x", "y"):
        assert out[True][ax] <= 1e-9
        assert out[False][ax] >= 30 * out[True][ax]  # the coupling is what the SISO plan leaves


def test_the_coupling_correction_cancels_the_model_response(model, test_model):
    """The 2x2 inversion leaves ~1e-5 of the residual ``w_ref - G u`` it starts from (measured:
    0.60 nm -> 1e-14 m on the nominal model, where the SISO plan is already right to its sampling
    limit and the table moves by 1 % of its peak; 172 nm -> 1e-12 m on the coupled test tube)."""
    from scanctl.planning.coupling import coupling_correction

    job = load_job(PAPER)
    sc = load_scanner(CONFIGS / "scanner-nominal.yaml")
    for m, du_bound in ((model, 0.02), (test_model, 2.0)):
        t0 = plan(job, sc, m)
        u, info = coupling_correction(m, t0.Ts, t0.u_ff, t0.w_ref)
        assert max(info["residual_rms_m_after"]) <= 1e-4 * max(info["residual_rms_m_before"])
        assert info["du_max_v"] <= du_bound * np.abs(t0.u_ff).max()
