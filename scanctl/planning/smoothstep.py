"""Smooth rest-to-rest steps Ψ for the motion planning of eq. (14).

Both steps are written in normalised time ``τ = t/T`` on ``[0, 1]``: ``Ψ(τ) = 0`` for
``τ <= 0``, ``Ψ(τ) = 1`` for ``τ >= 1``, ``Ψ(τ) + Ψ(1 - τ) = 1``. In physical time
``Ψ^(n)(t) = Ψ^(n)(τ) / T^n`` and ``∫_0^t Ψ = T ∫_0^τ Ψ``.

- :class:`GevreyStep` (eq. 14): ``Ψ(τ) = ∫_0^τ h / ∫_0^1 h`` with the Gevrey bump
  ``h(τ) = exp(-(τ(1-τ))^-σ)`` (Gevrey order ``1 + 1/σ``). Its derivatives come from the exact
  recursion for ``g = v^-σ``, ``h = e^-g``, ``v = τ(1-τ)``; its integral from
  ``∫_0^τ Ψ = (τ H(τ) - S(τ)) / H(1)`` with ``H = ∫ h`` and ``S = ∫ s h(s) ds`` tabulated once by
  Gauss-Legendre quadrature and completed by a Gauss-Legendre rule on the last partial panel.
- :class:`PolynomialStep`: ``Ψ(τ) = I_τ(r+1, r+1)`` (regularised incomplete beta), the
  polynomial of degree ``2r+1`` whose derivatives 1..r vanish at both ends, i.e. smoothness ``r``.
"""

from __future__ import annotations

import functools
from math import comb, factorial

import numpy as np
from scipy.special import beta, betainc

__all__ = ["SmoothStep", "GevreyStep", "PolynomialStep", "make_step"]

# h = exp(-g) is below the smallest normal double for g > ~708: treat it (and all its
# derivatives, which are h times powers of g-derivatives) as exactly zero there.
_G_MAX = 700.0


class SmoothStep:
    """Interface: a rest-to-rest step in normalised time with exact derivatives and integral."""

    name = "step"

    def derivatives(self, tau: np.ndarray, n_max: int) -> np.ndarray:
        """``(n_max + 1, len(tau))`` array of ``Ψ^(k)(τ)``, ``k = 0..n_max`` (normalised time)."""
        raise NotImplementedError

    def integral(self, tau: np.ndarray) -> np.ndarray:
        """``∫_0^τ Ψ(s) ds``; equals ``τ - 1/2`` for ``τ >= 1`` (by the symmetry of Ψ)."""
        raise NotImplementedError

    def derivatives_and_integral(self, tau: np.ndarray, n_max: int) -> tuple[np.ndarray, np.ndarray]:
        """Both :meth:`derivatives` and :meth:`integral` (implementations may share work)."""
        return self.derivatives(tau, n_max), self.integral(tau)

    def __call__(self, tau: np.ndarray) -> np.ndarray:
        return self.derivatives(tau, 0)[0]

    def _frame(self, tau: np.ndarray, n_max: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Output array with the constant parts filled in, and the interior mask."""
        tau = np.atleast_1d(np.asarray(tau, float))
        if n_max < 0:
            raise ValueError(f"n_max must be >= 0, got {n_max}")
        out = np.zeros((n_max + 1, tau.size))
        out[0, tau >= 1.0] = 1.0
        inside = (tau > 0.0) & (tau < 1.0)
        return tau, out, inside


class GevreyStep(SmoothStep):
    """Gevrey step of eq. (14), ``Ω(τ) = exp(-1/(τ(1-τ))^σ)``.

    Parameters
    ----------
    sigma : float
        Exponent σ > 0; Gevrey order ``1 + 1/σ``. σ = 1 is the measured best on a 3-mode model.
    panels, nodes : int
        Quadrature of ``H`` and ``S``: ``panels`` equal panels on [0, 1] with ``nodes``-point
        Gauss-Legendre rules (the defaults integrate ``h`` to ~1e-15 relative).
    """

    name = "gevrey"

    def __init__(self, sigma: float = 1.0, panels: int = 1024, nodes: int = 8):
        if not sigma > 0:
            raise ValueError(f"sigma must be > 0, got {sigma}")
        self.sigma = float(sigma)
        self._x, self._wq = np.polynomial.legendre.leggauss(nodes)
        self._edges = np.linspace(0.0, 1.0, panels + 1)
        a, b = self._edges[:-1, None], self._edges[1:, None]
        s = 0.5 * (a + b) + 0.5 * (b - a) * self._x  # (panels, nodes)
        w = 0.5 * (b - a) * self._wq
        hs = self.kernel(s)
        self._H = np.concatenate([[0.0], np.cumsum((w * hs).sum(axis=1))])
        self._S = np.concatenate([[0.0], np.cumsum((w * s * hs).sum(axis=1))])
        self.H1 = float(self._H[-1])  # ∫_0^1 h

    def kernel(self, tau: np.ndarray) -> np.ndarray:
        """``h(τ) = exp(-(τ(1-τ))^-σ)`` on (0, 1), 0 elsewhere (the unnormalised Ψ')."""
        tau = np.asarray(tau, float)
        v = tau * (1.0 - tau)
        out = np.zeros_like(v)
        ok = v > 0
        out[ok] = np.exp(-(v[ok] ** -self.sigma))
        return out

    def kernel_derivatives(self, tau: np.ndarray, n_max: int) -> np.ndarray:
        """``(n_max + 1, len(tau))``: ``h^(k)(τ)``, ``k = 0..n_max``, by the exact recursion.

        With ``v = τ(1-τ)`` (``v' = 1 - 2τ``, ``v'' = -2``), ``g = v^-σ``, ``h = e^-g``::

            g^(n+1) = -[(n+σ) v' g^(n) + (n(n-1)/2 + σ n) v'' g^(n-1)] / v
            h^(n+1) = -Σ_{k=0}^{n} C(n,k) g^(k+1) h^(n-k)

        Points where ``h`` underflows (``g > 700``, ``τ < ~1.4e-3`` for σ = 1) return 0.
        """
        tau = np.atleast_1d(np.asarray(tau, float))
        out = np.zeros((n_max + 1, tau.size))
        v = tau * (1.0 - tau)
        ok = v > 0
        ok[ok] = v[ok] ** -self.sigma < _G_MAX
        if not ok.any():
            return out
        t, vv = tau[ok], v[ok]
        dv, ddv, s = 1.0 - 2.0 * t, -2.0, self.sigma
        g = np.empty((n_max + 1, t.size))
        g[0] = vv**-s
        for n in range(n_max):
            acc = (n + s) * dv * g[n]
            if n >= 1:
                acc = acc + (0.5 * n * (n - 1) + s * n) * ddv * g[n - 1]
            g[n + 1] = -acc / vv
        h = np.empty_like(g)
        h[0] = np.exp(-g[0])
        for n in range(n_max):
            h[n + 1] = -sum(comb(n, k) * g[k + 1] * h[n - k] for k in range(n + 1))
        out[:, ok] = h
        return out

    def derivatives(self, tau: np.ndarray, n_max: int) -> np.ndarray:
        return self.derivatives_and_integral(tau, n_max, with_integral=False)[0]

    def integral(self, tau: np.ndarray) -> np.ndarray:
        """``∫_0^τ Ψ = (τ H(τ) - S(τ)) / H(1)`` (``H``, ``S`` by quadrature, not sample sums)."""
        return self.derivatives_and_integral(tau, 0)[1]

    def derivatives_and_integral(self, tau: np.ndarray, n_max: int,
                                 with_integral: bool = True) -> tuple[np.ndarray, np.ndarray]:
        tau, out, inside = self._frame(tau, n_max)
        integ = np.where(tau >= 1.0, tau - 0.5, 0.0)
        if inside.any():
            t = tau[inside]
            H, S = self._moments(t, with_integral)
            out[0, inside] = H / self.H1
            if n_max >= 1:
                out[1:, inside] = self.kernel_derivatives(t, n_max - 1) / self.H1
            if with_integral:
                integ[inside] = (t * H - S) / self.H1
        return out, integ

    def _moments(self, tau: np.ndarray, second: bool) -> tuple[np.ndarray, np.ndarray | None]:
        """``H(τ) = ∫_0^τ h`` and ``S(τ) = ∫_0^τ s h(s) ds`` for τ in (0, 1): the tabulated
        value at the panel edge below τ plus a Gauss-Legendre rule on the partial panel."""
        i = np.clip(np.searchsorted(self._edges, tau, side="right") - 1, 0, self._edges.size - 2)
        a = self._edges[i]
        half = 0.5 * (tau - a)[:, None]
        s = a[:, None] + half * (1.0 + self._x)
        f = self.kernel(s) * (half * self._wq)
        H = self._H[i] + f.sum(axis=1)
        S = self._S[i] + (s * f).sum(axis=1) if second else None
        return H, S


class PolynomialStep(SmoothStep):
    """Polynomial step ``Ψ(τ) = I_τ(r+1, r+1)``, degree ``2r+1``, smoothness ``r``.

    ``Ψ'(τ) = τ^r (1-τ)^r / B(r+1, r+1)``; derivatives 1..r vanish at τ = 0 and 1, so
    ``Ψ^(r+1)`` is the first to jump. For a u that needs ``Ψ^(2m)`` (and ``Ψ^(2m+1)`` with the
    damped design) use ``r = 2m + 1``.
    """

    name = "polynomial"

    def __init__(self, smoothness: int):
        if smoothness < 1:
            raise ValueError(f"smoothness must be >= 1, got {smoothness}")
        self.r = int(smoothness)
        self._norm = 1.0 / beta(self.r + 1, self.r + 1)

    def derivatives(self, tau: np.ndarray, n_max: int) -> np.ndarray:
        tau, out, inside = self._frame(tau, n_max)
        if not inside.any():
            return out
        t, r = tau[inside], self.r
        a = r + 1
        out[0, inside] = betainc(a, a, t)
        # d^k/dτ^k [τ^r (1-τ)^r] by Leibniz with exact falling factorials
        for n in range(1, n_max + 1):
            k = n - 1
            acc = np.zeros_like(t)
            for j in range(max(0, k - r), min(k, r) + 1):
                p = factorial(r) // factorial(r - j)
                q = factorial(r) // factorial(r - (k - j))
                acc += comb(k, j) * p * q * (-1) ** (k - j) * t ** (r - j) * (1 - t) ** (r - k + j)
            out[n, inside] = self._norm * acc
        return out

    def integral(self, tau: np.ndarray) -> np.ndarray:
        """``∫_0^τ Ψ = τ I_τ(a, a) - ½ I_τ(a+1, a)``, ``a = r + 1`` (exact)."""
        tau = np.atleast_1d(np.asarray(tau, float))
        a = self.r + 1
        t = np.clip(tau, 0.0, 1.0)
        out = t * betainc(a, a, t) - 0.5 * betainc(a + 1, a, t)
        return np.where(tau >= 1.0, tau - 0.5, np.where(tau <= 0.0, 0.0, out))


@functools.lru_cache(maxsize=32)
def make_step(kind: str, sigma: float = 1.0, modes: int = 3) -> SmoothStep:
    """The step a job asks for: ``gevrey`` (σ) or ``polynomial`` (smoothness ``2m + 1``).

    Memoised: a step is immutable once built, and building one integrates H and S once."""
    if kind == "gevrey":
        return GevreyStep(sigma)
    if kind == "polynomial":
        return PolynomialStep(2 * modes + 1)
    raise ValueError(f"unknown step kind {kind!r}")
