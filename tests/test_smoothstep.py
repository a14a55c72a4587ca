"""Smooth steps: exact derivatives and integral against independent numerics."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from scipy.integrate import IntegrationWarning, quad

from scanctl.planning.smoothstep import GevreyStep, PolynomialStep, make_step

STEPS = [GevreyStep(0.5), GevreyStep(1.0), GevreyStep(2.0), PolynomialStep(3), PolynomialStep(7)]
IDS = ["gevrey0.5", "gevrey1", "gevrey2", "poly3", "poly7"]
N_MAX = 10  # beyond the 2m + 1 = 7 a 3-mode damped plan needs


def bump(step, s: float) -> float:
    """Ψ'(τ) written out independently of the module: the unnormalised kernel of each step."""
    if not 0 < s < 1:
        return 0.0
    v = s * (1 - s)
    if isinstance(step, GevreyStep):
        return float(np.exp(-(v ** -step.sigma)))
    return float(v**step.r)


def integrate(f, a: float, b: float) -> float:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", IntegrationWarning)  # roundoff notes near 1e-16
        return quad(f, a, b, epsabs=0.0, epsrel=1e-13, limit=400)[0]


@pytest.mark.parametrize("step", STEPS, ids=IDS)
def test_psi_is_normalised_integral_of_the_bump(step):
    norm = integrate(lambda s: bump(step, s), 0, 1)
    for tau in (0.05, 0.2, 0.5, 0.77, 0.99):
        want = integrate(lambda s: bump(step, s), 0, tau) / norm
        # quad at epsrel 1e-13 and a table + Gauss rule at ~1e-15: 1e-12 has margin for both
        assert step(np.array([tau]))[0] == pytest.approx(want, abs=1e-12)
    d1 = step.derivatives(np.array([0.3, 0.5]), 1)[1]
    assert d1 == pytest.approx([bump(step, 0.3) / norm, bump(step, 0.5) / norm], rel=1e-12)


def gauss(a: float, b: float, panels: int = 1000, nodes: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """Composite Gauss-Legendre nodes and weights on [a, b] (exact for the polynomial step,
    spectrally accurate for the C∞ Gevrey integrands)."""
    x, w = np.polynomial.legendre.leggauss(nodes)
    e = np.linspace(a, b, panels + 1)
    lo, hi = e[:-1, None], e[1:, None]
    return (0.5 * (lo + hi) + 0.5 * (hi - lo) * x).ravel(), (0.5 * (hi - lo) * w).ravel()


@pytest.mark.parametrize("step", STEPS, ids=IDS)
def test_each_derivative_integrates_to_the_previous_one(step):
    """∫_a^b Ψ^(n+1) = Ψ^(n)(b) - Ψ^(n)(a) for n = 0..N_MAX-1, by composite quadrature.

    Only Ψ' is closed-form (checked above); this chains every higher derivative to it. A wrong
    coefficient in the recursion gives an O(1) relative error; the quadrature (1000 × 24 nodes)
    and the recursion's rounding (measured <= 4e-14 of max |Ψ^(n)|) stay far below 1e-10.
    The polynomial step is checked up to n = r: Ψ^(r+1) jumps at the ends, so the identity
    holds from there on only with Dirac terms.
    """
    grid = np.linspace(0.0, 1.0, 2001)
    D = step.derivatives(grid, N_MAX)
    top = N_MAX if isinstance(step, GevreyStep) else min(N_MAX, step.r + 1)
    for a, b in [(0.0, 0.2), (0.15, 0.45), (0.3, 0.8), (0.6, 1.0), (0.0, 1.0)]:
        s, w = gauss(a, b)
        Ds = step.derivatives(s, top)
        ends = step.derivatives(np.array([a, b]), top)
        for n in range(top):
            got = w @ Ds[n + 1]
            assert abs(got - (ends[n, 1] - ends[n, 0])) <= 1e-10 * np.abs(D[n]).max(), (n, a, b)


@pytest.mark.parametrize("step", STEPS, ids=IDS)
def test_low_orders_match_finite_differences(step):
    """5-point central differences of Ψ^(n-1) give Ψ^(n) to O(δ⁴ Ψ^(n+4)), n = 1..3.

    With δ = 1e-3 the truncation term δ⁴/30·|Ψ^(n+4)| is <= 1e-12·max|Ψ^(n+4)| and rounding
    is ~1e-16/δ = 1e-13 of the values: the 1e-6 relative bound holds with margin for both.
    """
    tau = np.linspace(0.05, 0.95, 37)
    d = 1e-3
    stencil = [(-2, 1 / 12), (-1, -2 / 3), (1, 2 / 3), (2, -1 / 12)]
    D = step.derivatives(tau, 7)
    for n in range(1, 4):
        fd = sum(c * step.derivatives(tau + k * d, n - 1)[n - 1] for k, c in stencil) / d
        assert np.abs(fd - D[n]).max() <= 1e-6 * np.abs(D[n]).max(), n


@pytest.mark.parametrize("step", STEPS, ids=IDS)
def test_symmetry_and_outside_values(step):
    tau = np.linspace(0.0, 1.0, 1001)
    D = step.derivatives(tau, N_MAX)
    Dm = step.derivatives(1.0 - tau, N_MAX)
    assert np.abs(D[0] + Dm[0] - 1.0).max() < 1e-14  # Ψ(τ) + Ψ(1-τ) = 1
    for n in range(1, N_MAX + 1):  # Ψ^(n)(1-τ) = (-1)^(n+1) Ψ^(n)(τ)
        assert np.abs(Dm[n] - (-1) ** (n + 1) * D[n]).max() <= 1e-12 * np.abs(D[n]).max()
    out = step.derivatives(np.array([-1.0, -1e-9, 0.0, 1.0, 1.0 + 1e-9, 5.0]), N_MAX)
    assert out[0].tolist() == [0, 0, 0, 1, 1, 1]
    assert not out[1:].any()
    assert np.all(np.isfinite(D))


def test_gevrey_underflow_region_is_zero_not_nan():
    step = GevreyStep(1.0)
    tau = np.array([1e-12, 1e-6, 1e-4, 1e-3, 1 - 1e-4])
    D = step.derivatives(tau, 12)
    assert np.all(np.isfinite(D))
    assert not D[1:, :3].any()  # h = e^(-1/v) < 1e-300 there: set to exactly 0


@pytest.mark.parametrize("step", STEPS, ids=IDS)
def test_integral_is_exact(step):
    tau = np.array([0.0, 0.1, 0.25, 0.5, 0.8, 1.0, 1.5, 40.0])
    F = step.integral(tau)
    for t, f in zip(tau, F, strict=True):
        want = integrate(lambda s: step(np.array([s]))[0], 0, min(t, 1.0)) + max(t - 1.0, 0.0)
        assert f == pytest.approx(want, abs=1e-13), t
    assert step.integral(np.array([1.0]))[0] == pytest.approx(0.5, abs=1e-15)  # by symmetry
    s = np.linspace(0, 1, 501)  # F(1-τ) = 1/2 - τ + F(τ)
    assert np.abs(step.integral(1 - s) - (0.5 - s + step.integral(s))).max() < 1e-14
    d = 1e-4  # dF/dτ = Ψ, central difference error δ²/6·|Ψ''| <= 2e-8·max|Ψ''|
    fd = (step.integral(s + d) - step.integral(s - d)) / (2 * d)
    assert np.abs(fd - step(s)).max() < 1e-7 * max(1.0, np.abs(step.derivatives(s, 2)[2]).max())


def test_integral_summed_over_many_steps_does_not_drift():
    """1024 velocity steps back to back: the exact integral lands on the closed-form sum.

    A rectangle sum of Ψ at 25 samples per step would be off by Ts/2 per step (~2 % of T each).
    """
    step = GevreyStep(1.0)
    total = sum(step.integral(np.array([1.0]))[0] for _ in range(1024))
    assert total == pytest.approx(512.0, rel=1e-14)


def test_polynomial_smoothness():
    r = 7
    step = PolynomialStep(r)
    D = step.derivatives(np.array([1e-6, 1 - 1e-6]), r + 1)
    # Ψ^(n) ~ τ^(r+1-n) near 0: derivatives 1..r vanish at the ends, Ψ^(r+1) does not
    assert np.all(np.abs(D[1 : r + 1]) < 1e-3 * np.abs(D[r + 1]).max())
    assert abs(D[r + 1, 0]) > 1.0
    assert make_step("polynomial", modes=3).r == 7


def test_make_step_and_bad_arguments():
    assert isinstance(make_step("gevrey", 1.5), GevreyStep)
    with pytest.raises(ValueError):
        make_step("cubic")
    with pytest.raises(ValueError):
        GevreyStep(0.0)
    with pytest.raises(ValueError):
        PolynomialStep(0)
