"""Exact ZOH discretisation of the modal model."""

import numpy as np
import pytest

from plant_sim.modal import ModalModel
from plant_sim.zoh import discretize, simulate


def one_mode(f=850.0, zeta=0.005, b=2.0, c=3.0):
    w = 2 * np.pi * f
    return ModalModel(np.array([w]), np.array([[b, 0.0]]), np.array([[c], [0.0]]),
                      np.array([zeta]), ("x",))


def test_step_response_matches_continuous_solution():
    m = one_mode()
    Ts, N = 2e-5, 4000
    u = np.zeros((N, 2))
    u[:, 0] = 1.5
    w = simulate(m, u, Ts)[:, 0]
    # x(t) for a step F = b u: (F / w^2) (1 - e^{-z w t} (cos wd t + z w / wd sin wd t))
    wn, z = m.omega_rad_s[0], m.zeta[0]
    wd = wn * np.sqrt(1 - z * z)
    t = np.arange(N) * Ts
    x = 3.0 / wn**2 * (1 - np.exp(-z * wn * t) * (np.cos(wd * t) + z * wn / wd * np.sin(wd * t)))
    np.testing.assert_allclose(w, 1.5 * 2.0 * x, atol=1e-12 * abs(x).max())


def test_filter_and_state_update_agree(nominal_model):
    Ts = 2e-5
    rng = np.random.default_rng(1)
    u = rng.normal(size=(3000, 2))
    w = simulate(nominal_model, u, Ts)
    d = discretize(nominal_model, Ts)
    s = np.zeros((d.n_modes, 2))
    w2 = np.empty_like(w)
    held = np.zeros(2)
    for n in range(u.shape[0]):
        w2[n] = d.output(s, held)
        s, held = d.step(s, u[n]), u[n]
    np.testing.assert_allclose(w, w2, atol=1e-12 * abs(w).max())
    assert w[0] == pytest.approx([0.0, 0.0])  # the output at tick 0 precedes u[0]


def test_the_model_carries_the_fe_static_compliance(nominal_model, test_model, tmp_path):
    """d_static = G_FE - sum c b^T / w^2: the model's static gain is the full FE solve's, the
    dropped modes' share is a few tenths of a per cent (measured: ten modes carry 98 %)."""
    for m in (nominal_model, test_model):
        np.testing.assert_allclose(m.static_gain(), m.static_gain_fe, rtol=1e-12, atol=1e-24)
        share = m.d_static[0, 0] / m.static_gain_fe[0, 0]
        assert 0.0 < share < 0.01, share
        np.testing.assert_allclose(m.frf(np.array([0.0]))[0], m.static_gain_fe, rtol=1e-12, atol=1e-24)
    from plant_sim.modal import load_model

    back = load_model(nominal_model.save(tmp_path / "m.npz"))
    np.testing.assert_array_equal(back.d_static, nominal_model.d_static)


def test_the_plant_chain_answers_through_the_residual_compliance(nominal_model):
    """The one plant chain (ModalPlant, used by the sim driver and the SIL plant) equals the
    offline simulation, residual compliance included: w[n] = C x[n] + D u[n-1]."""
    from plant_sim.chain import ModalPlant

    Ts = 2e-5
    u = np.random.default_rng(3).normal(size=(500, 2)) * 10.0
    w = simulate(nominal_model, u, Ts)
    p = ModalPlant(nominal_model, Ts)
    w2 = np.empty_like(w)
    for n in range(u.shape[0]):
        w2[n] = p.wx, p.wy
        p.step(*u[n])
    np.testing.assert_allclose(w2, w, atol=1e-12 * abs(w).max())
    # and the residual path is really there: a step answers at once by D, before any mode moves
    p.reset()
    p.step(1.0, 0.0)
    modal = (nominal_model.c @ p.s[: nominal_model.n_modes])[0]
    assert p.wx == pytest.approx(nominal_model.d_static[0, 0] + modal)
    assert abs(p.wx) > 0.5 * nominal_model.d_static[0, 0]
