"""The exact propagation of the modal plant over any interval (plant_sim.exact_zoh)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm

from plant_sim.chain import ModalPlant
from plant_sim.exact_zoh import ExactModal
from plant_sim.hysteresis import Creep
from plant_sim.modal import ModalModel


def _model(creep: bool = False, residual: bool = True) -> ModalModel:
    """Three modes spanning the tube's range (850 Hz, 14 kHz, 25 kHz; light and heavier damping),
    coupled inputs and outputs, a residual compliance: every path of the update."""
    w = 2 * np.pi * np.array([850.0, 14.3e3, 25e3])
    b = np.array([[3.0, 0.2], [-0.5, 2.0], [1.0, 1.0]]) * 1e3
    c = np.array([[1.0, 0.1, -0.4], [0.05, 0.8, 0.3]]) * 1e-3
    d = np.array([[2e-8, 1e-9], [-1e-9, 1.5e-8]]) if residual else np.zeros((2, 2))
    cr = Creep(np.array([1e-3, 0.1]), np.array([[0.02, 0.03], [0.01, 0.04]])) if creep else None
    m = ModalModel(w, b, c, np.array([0.005, 0.02, 0.3]), ("x", "y", "xy"), d_static=d)
    return m.with_nonlinearity(None, cr)


def _state(ex: ExactModal, rng) -> np.ndarray:
    """A state of realistic size: displacements of 1 µm-ish per mode, velocities of w x."""
    n = ex.omega.size
    s = np.empty(ex.n_states)
    s[:n] = rng.standard_normal(n) * 1e-3 / ex.omega**2 * 1e3
    s[n:2 * n] = rng.standard_normal(n) * s[:n].std() * ex.omega
    s[2 * n:] = rng.standard_normal(ex.n_states - 2 * n)
    return s


def _expm_mode(w: float, z: float, dt: float, x: float, v: float, f: float) -> tuple[float, float]:
    """The mode's exact answer from scipy's expm, on the balanced coordinates (w x, v, f / w):
    there the generator is w [[0, 1, 0], [-1, -2 zeta, 1], [0, 0, 0]], of norm ~ w, so expm's
    scaling and squaring keeps every component to ~1e-15 of the state's size."""
    F = w * np.array([[0.0, 1.0, 0.0], [-1.0, -2 * z, 1.0], [0.0, 0.0, 0.0]])
    y = expm(F * dt) @ np.array([w * x, v, f / w])
    return y[0] / w, y[1]


@pytest.mark.parametrize("dt", [1e-8, 3.7e-7, 7e-6, 2e-5, 1.3e-4, 2e-3])
def test_modes_match_expm_over_any_interval(dt):
    """A held force over any interval, from a fraction of a microsecond (a command arriving just
    before the next) to many periods of the first mode: equal to expm to 1e-12 of the state."""
    m = _model()
    ex = ExactModal.from_model(m)
    rng = np.random.default_rng(1)
    s = _state(ex, rng)
    ux, uy = 7.5, -3.25
    ref = s.copy()
    n = m.n_modes
    for k in range(n):
        f = m.b[k, 0] * ux + m.b[k, 1] * uy
        ref[k], ref[n + k] = _expm_mode(m.omega_rad_s[k], m.zeta[k], dt, s[k], s[n + k], f)
    ex.advance(s, dt, ux, uy)
    w = m.omega_rad_s
    # the balanced norm of each mode: sqrt((w x)^2 + v^2)
    scale = np.hypot(w * ref[:n], ref[n:2 * n]) + np.abs(m.b @ [ux, uy]) / w
    err = np.hypot(w * (s[:n] - ref[:n]), s[n:2 * n] - ref[n:2 * n])
    assert np.all(err <= 1e-12 * scale), err / scale
    assert s[2 * n:] == pytest.approx([ux, uy], abs=0)  # the held input for D


@pytest.mark.parametrize("creep", [False, True])
def test_one_period_is_the_fixed_period_zoh(creep):
    """At dt = Ts the closed form is the fixed-period update ModalPlant runs (expm there), creep and
    residual compliance included, to 1e-12 relative of each state group; and so is the output."""
    Ts = 2e-5
    m = _model(creep=creep)
    ex = ExactModal.from_model(m)
    plant = ModalPlant(m, Ts, m.creep)
    assert plant.n2 == ex.n_states
    rng = np.random.default_rng(2)
    n = m.n_modes
    for _ in range(5):
        s0 = _state(ex, rng)
        ux, uy = rng.uniform(-10, 10, 2)
        plant._buf[plant._cur][: plant.n2] = s0
        plant.step(ux, uy)
        s = s0.copy()
        ex.advance(s, Ts, ux, uy)
        ref = plant.s
        for part in (slice(0, n), slice(n, 2 * n), slice(2 * n, None)):
            assert np.max(np.abs(s[part] - ref[part])) <= 1e-12 * np.max(np.abs(ref[part]))
        wx, wy = ex.output(s)
        assert (wx, wy) == pytest.approx((plant.wx, plant.wy), rel=1e-12, abs=1e-12 * abs(plant.wx))


def test_split_interval_equals_whole():
    """Holding a command over dt1 then dt2 is holding it over dt1 + dt2 (the semigroup property of
    the exact solution; creep aside, whose coupling is sampled at each start)."""
    m = _model()
    ex = ExactModal.from_model(m)
    rng = np.random.default_rng(3)
    s = _state(ex, rng)
    a, b = s.copy(), s.copy()
    ex.advance(a, 1.3e-5, 2.0, -1.0)
    ex.advance(a, 0.7e-5, 2.0, -1.0)
    ex.advance(b, 2.0e-5, 2.0, -1.0)
    n, w = m.n_modes, m.omega_rad_s
    err = np.hypot(w * (a[:n] - b[:n]), a[n:2 * n] - b[n:2 * n])
    assert np.all(err <= 1e-12 * np.hypot(w * b[:n], b[n:2 * n]))
    assert np.array_equal(a[2 * n:], b[2 * n:])


def test_zero_interval_changes_nothing_but_the_held_input():
    m = _model()
    ex = ExactModal.from_model(m)
    s = _state(ex, np.random.default_rng(4))
    s0 = s.copy()
    ex.advance(s, 0.0, 1.0, 2.0)
    assert np.array_equal(s[:6], s0[:6])
    assert list(s[6:]) == [1.0, 2.0]


def test_mode_coefficients_are_the_discretisation_at_ts():
    """Phi(Ts), Gam(Ts) in closed form against plant_sim.zoh.discretize (scipy's expm)."""
    from plant_sim.exact_zoh import mode_coefficients
    from plant_sim.zoh import discretize

    m = _model()
    d = discretize(m, 2e-5)
    phi, gam = np.empty((3, 2, 2)), np.empty((3, 2))
    mode_coefficients(m.omega_rad_s, m.zeta, 2e-5, phi, gam)
    assert np.allclose(phi, d.Ad, rtol=1e-12, atol=0)
    assert np.allclose(gam, d.Bd, rtol=1e-12, atol=0)


@pytest.mark.parametrize("zeta", [0.005, 0.3, 0.9])
@pytest.mark.parametrize("wdt", [1e-6, 1e-4, 1e-2, 0.1, 0.45])
def test_a_short_hold_from_rest_keeps_its_digits(wdt, zeta):
    """A command held for a small fraction of a mode's period, from rest (what a command arriving
    just before the next sample does): against the Taylor series of the exact solution,
    x^(k+2) = -2 zeta w x^(k+1) - w^2 x^(k) from x = x' = 0, x'' = f, summed to convergence
    (for w dt < 0.5 each term is below a half of the one before: 30 terms are exact to rounding;
    the closed form takes over at 0.5, covered by the expm tests).
    The naive 1 - Phi_00 loses (w dt)^-2 of relative precision here (1e-4 at w dt = 1e-6)."""
    from math import factorial

    w = 2 * np.pi * 850.0
    m = ModalModel(np.array([w]), np.array([[1.0, 0.0]]), np.array([[1.0], [0.0]]), np.array([zeta]), ("x",))
    ex = ExactModal.from_model(m)
    dt = wdt / w
    d = [0.0, 0.0, 1.0]
    for _ in range(30):
        d.append(-2 * zeta * w * d[-1] - w * w * d[-2])
    x_ref = sum(d[i] * dt**i / factorial(i) for i in range(len(d)))
    v_ref = sum(d[i + 1] * dt**i / factorial(i) for i in range(len(d) - 1))
    s = np.zeros(ex.n_states)
    ex.advance(s, dt, 1.0, 0.0)
    assert s[0] == pytest.approx(x_ref, rel=1e-12, abs=0) and s[1] == pytest.approx(v_ref, rel=1e-12, abs=0)
