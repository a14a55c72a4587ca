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
    for n in range(u.shape[0]):
        w2[n] = d.output(s)
        s = d.step(s, u[n])
    np.testing.assert_allclose(w, w2, atol=1e-12 * abs(w).max())
    assert w[0] == pytest.approx([0.0, 0.0])  # the output at tick 0 precedes u[0]
