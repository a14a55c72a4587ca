"""The controller a job runs, designed for that job from the design model alone (``gains: auto``).

Structure (:mod:`.laws`): PI plus parallel second-order terms,

``K(z) = kp + ki Ts z/(z - 1) + sum_m Ts [c_m z/(z - p_m) + conj(c_m) z/(z - conj(p_m))]``,

with the poles fixed before the design and the residues designed:

- **resonators** (undamped poles) at the harmonics ``k f_fast`` of the job's fast axis that carry
  the most of the error the loop must remove: the internal model of a raster's periodic errors
  (Francis & Wonham, Automatica 12:457, 1976). A raster's errors are periodic: the y triangle's
  (odd harmonics), the x staircase's (every line, even harmonics), and what the x–y coupling of
  a real tube carries from one axis into the other (the triangle in x): a SISO loop rejects them
  where it has gain, and a resonator gives it infinite gain exactly there;
- **shaping terms**, damped poles at fixed multiples of the first mode and of the rate, which
  let the design damp the first bending mode and roll the loop off past it.

Method: a fixed-structure frequency-domain design by convex optimisation on frequency
responses of several models (Karimi & Galdos, "Fixed-order H-infinity controller design for
nonparametric models by convex optimization", Automatica 46:1388, 2010; Karimi, Nicoletti & Zhu,
"Robust H-infinity controller design using frequency-domain data via convex optimization",
Int. J. Robust Nonlinear Control 28:3766, 2018). ``K`` is linear in its residues, and for a
controller ``Kc`` that stabilises plant ``G_i``,

``l_i(K) = Re[(1 + G_i K) conj(1 + G_i Kc)] / |1 + G_i Kc| <= |1 + G_i K|``

is linear in the residues; ``l_i > 0`` on the whole unit circle keeps ``K`` stabilising ``G_i``
(the Nyquist winding of ``1 + G_i K`` cannot change) and ``l_i >= 1/ms_max`` bounds ``|S_i|``.
Each iteration is one linear programme (HiGHS) over the residues, linearised at the last
controller:

- ``l_i >= 1/ms_max`` on the frequency family ``P_(d,g)`` (every mode frequency ``× (1 + d)``,
  ``d = 0, ±uncertainty``; static gain ``× (1 + g)``, ``g = ±gain_uncertainty``),
- ``l_i >= 0.2`` for ``d = ±stability_range`` (stability with a margin),
- ``l_i >= |G_i| / (1.2 G0)`` on both, softly (``|G S| <= 1.2 G0``: the input disturbance's gain
  to the output bounded, so the first mode is damped to ``zeta ~ 0.4``),
- every resonator's closed-loop pole inside the unit circle, converging at 1 Hz at least
  (``Re(c_h T_h) >= 2 pi``, ``T_h`` the loop seen by the resonator, the phase-compensation rule of
  Yepes et al., IEEE Trans. Power Electron. 25:1692, 2010), and an integrator whose corner
  ``ki / kp`` lies at 0.1 f1 at least,
- ``|K| G0 <= k_max`` above 1.5 f1 (the sensor noise the loop passes on),
- minimising a tangent-plane bound on ``sum_f W(f) max_i |S_i(f)|^2`` (by Parseval the mean squared
  fraction of the error the loop leaves), for the worst of four groups: the error the
  feedforward leaves on the family for this job's tables, per axis, and per axis the other
  axis's reference (what an x–y coupling of any size carries over: the plant's is never seen);
  the groups are weighted by their last cost (multiplicative weights towards the minimax).

The grid is refined where a finer one finds a bound broken (cutting planes), and every iterate is
checked on the eigenvalues of the discrete closed loop at 5 points over ±stability_range (no pole
decaying slower than 0.5 Hz); an iterate that fails is halved back towards the last good one.
The design never sees the plant model.

It starts from a gentle integrator alone (the plant is stable; the LP keeps the integrator's
pole, so it must be there from the start): a first stage designs the PI and the shaping terms for
the rate, whatever the job (cached per rate: a gain schedule later jobs at that rate start from);
then the resonators join with small phase-compensated gains, and the second stage designs
everything for the job; resonators too slow to converge within the scan are left out. Designs are
cached in ``$SCANCTL_CACHE/designs`` by a hash of everything they depend on (:func:`design_key`),
written atomically; :func:`predict` computes the worst error fractions a design leaves on the
family, over the active samples as a run measures them.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from plant_sim.files import atomic_write
from plant_sim.modal import ModalModel
from plant_sim.schema import ConfigError
from scanctl.config.controller import AutoSettings, ControllerSettings, Term
from scanctl.feedback.uncertainty import resolve_auto

log = logging.getLogger(__name__)

__all__ = ["DESIGN_VERSION", "scaled_model", "RasterFeatures", "AutoDesign", "design_dir", "design_key",
           "features_of", "shaping_poles", "Basis", "design_controller", "predict", "controller_for"]

DESIGN_VERSION = "auto-2"  # bump when the method changes what a key designs

# What every design guarantees besides controller.auto (ms_max on the frequency family, stability
# over the stability range): constants of the method, in the cache key through DESIGN_VERSION.
STAB_BOUND = 0.2  # |1 + L| >= 0.2 on the stability family (|S| <= 5 there), on the fine grid
PS_MAX = 1.2  # |G S| <= PS_MAX G0 on both families: the first mode damped to zeta ~ 1 / (2 PS_MAX)
SIGMA_MIN_HZ = 1.0  # every resonator converges at least this fast on the design model (rate / 2 pi)
SIGMA_FLOOR_HZ = 0.5  # no closed-loop pole of the stability family decays slower (0.32 s)
BASE_FLOOR_HZ = 2.0  # nor, in the per-rate base, slower than this (half the first mode's own 4.2 Hz)
KI_START_G0 = 20.0  # the base's first integrator (rad/s), inside the PI-alone limit of ~57 rad/s
KI_MIN_G0 = 50.0  # ki G0 at least (rad/s) once the integrator has joined
KI_CORNER = 0.1  # ki / kp >= 2 pi KI_CORNER f1: the integrator acts a decade below the first mode
W_TAU = 10.0  # cost of falling short of the damping bound (a cost of 1: all the error left)
# The numerics (speed, not what is guaranteed: every iterate is checked on the fine grid and on the
# eigenvalues)
BASE_ITERS, JOB_ITERS = 2, 5  # sequential LPs of the per-rate base and of the job's design
PRUNE_BELOW = 0.5  # a resonator whose decay rate x the scan's duration is below this is left out
CUT_ROUNDS = 3  # LP re-solves with cutting planes per iteration; then the step is halved
MAX_ACTIVE = 60  # frequencies in the cost: the largest weights (99.8 % of it at most), + 15 per group
ROW_FACTOR = 3.0  # a |1 + L| row enters the LP where |1 + L| is within this factor of its bound
PAD_S = 1.3  # zero padding past a job: 4 decay times of the slowest pole allowed (0.5 Hz)
_DUMP: list | None = None  # set to a list to collect the LPs (bench, debugging)


def design_dir() -> Path:
    """``$SCANCTL_CACHE/designs``, next to the model cache."""
    from plant_sim.cache import cache_dir

    return cache_dir().parent / "designs"


@dataclass(frozen=True)
class RasterFeatures:
    """What of a job its design depends on (besides the model and the rate).

    The loop is linear, so the range and the centre do not matter (each error channel is
    normalised); the shape of the raster in time does.
    """

    mode: str  # 2dof (the loop corrects the feedforward) or feedback (it tracks the raster alone)
    fast_axis_hz: float
    lines: int
    transition_s: float  # as planned (the planner may lengthen the job's)
    approach_s: float
    range_mode: str
    planner: tuple[tuple[str, Any], ...]  # the planner's settings (they shape u_ff)

    def as_dict(self) -> dict[str, Any]:
        return {**dataclasses.asdict(self), "planner": dict(self.planner)}


def features_of(table: Any, mode: str) -> RasterFeatures:
    """The :class:`RasterFeatures` of a planned table (``table.meta``) run in ``mode``.

    Parameters
    ----------
    table : a :class:`scanctl.planning.table.FeedforwardTable`.
    mode : ``2dof`` or ``feedback``.
    """
    m = table.meta
    return RasterFeatures(mode, round(0.5 / float(m["line_s"]), 9), int(m["lines"]),
                          round(float(m["transition_s"]), 12), round(float(m["approach_s"]), 12),
                          str(m["range_mode"]), tuple(sorted(dict(m["planner"]).items())))


def design_key(model_hash: str, rate_hz: float, amp_gain: float, auto: AutoSettings,
               features: RasterFeatures | None) -> str:
    """sha256 (24 hex) of everything a design depends on (``features=None``: the rate's base).

    Parameters
    ----------
    model_hash : the design model's hash (:func:`scanctl.planning.planner.model_hash`).
    rate_hz : the control rate.
    amp_gain : ``dac.amp_gain`` (the loop sees the model through it).
    auto : the ``controller.auto`` settings (bounds and structure).
    features : the raster's, or ``None`` for the per-rate base.
    """
    blob = json.dumps({"version": DESIGN_VERSION, "model": model_hash, "rate_hz": float(rate_hz),
                       "amp_gain": float(amp_gain), "auto": dataclasses.asdict(auto),
                       "raster": None if features is None else features.as_dict()}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:24]


def scaled_model(m: ModalModel, d: float, g: float = 0.0) -> ModalModel:
    """The design model with every frequency ``× (1 + d)`` and the static gain ``× (1 + g)``
    (every modal input gain ``× (1 + d)^2 (1 + g)``: a mass change leaves the stiffness alone)."""
    return dataclasses.replace(m, omega_rad_s=m.omega_rad_s * (1 + d), b=m.b * (1 + d) ** 2 * (1 + g),
                               d_static=m.d_static * (1 + g))


# ----- the basis ------------------------------------------------------------------------------

def shaping_poles(f1: float, Ts: float) -> list[tuple[float, float]]:
    """``(freq_hz, zeta)`` of the damped terms: around the first mode and at fractions of the rate,
    those below 0.4 of the rate (closer than 15 % to another one dropped)."""
    cand = [(0.5 * f1, 0.7), (f1, 0.3), (1.6 * f1, 0.5), (2.5 * f1, 0.5), (4 * f1, 0.5),
            (0.1 / Ts, 0.6), (0.2 / Ts, 0.6)]
    out: list[tuple[float, float]] = []
    for f, z in sorted(cand):
        if f < 0.4 / Ts and all(abs(f / g - 1) > 0.15 for g, _ in out):
            out.append((f, z))
    return out


class Basis:
    """``K = Phi theta``: the controller's frequency response as a linear map of its parameters
    ``theta = [kp, ki, (Re c, Im c) per term]``, each scaled to a loop gain of order one.

    Parameters
    ----------
    Ts : the period.
    G0 : the static gain the parameters are scaled by (m/V).
    f1 : the first mode (Hz), the integrator's scale.
    terms : ``(freq_hz, zeta)`` of every term.
    """

    def __init__(self, Ts: float, G0: float, f1: float, terms: list[tuple[float, float]]):
        self.Ts, self.G0, self.f1 = Ts, G0, f1
        self.freq = np.array([t[0] for t in terms], float)
        self.zeta = np.array([t[1] for t in terms], float)
        w = 2 * np.pi * self.freq
        self.p = np.exp(w * (-self.zeta + 1j * np.sqrt(1 - self.zeta**2)) * Ts)
        self.scale = np.concatenate([[1 / G0, 2 * np.pi * f1 / G0], np.repeat(w / G0, 2)])

    @property
    def n(self) -> int:
        return 2 + 2 * self.freq.size

    def response(self, f_hz: np.ndarray) -> np.ndarray:
        """``(F, n)``: each parameter's contribution to ``K(e^{j w Ts})`` (no frequency may be a pole)."""
        z = np.exp(2j * np.pi * np.asarray(f_hz, float) * self.Ts)[:, None]
        a = self.Ts * z / (z - self.p)
        b = self.Ts * z / (z - np.conj(self.p))
        cols = np.empty((z.shape[0], self.n), complex)
        cols[:, 0] = 1.0
        cols[:, 1] = self.Ts * z[:, 0] / (z[:, 0] - 1)
        cols[:, 2::2] = a + b
        cols[:, 3::2] = 1j * (a - b)
        return cols * self.scale

    def ss(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """``(A, B, C, D)`` of ``theta``'s controller, states ``[integ, terms...]`` (as
        :func:`.laws.controller_ss` without the damping loop)."""
        v = theta * self.scale
        Ts = self.Ts
        m = self.freq.size
        n = 1 + 2 * m
        A, B, C = np.zeros((n, n)), np.zeros(n), np.zeros(n)
        ki_ts = max(v[1], 0.0) * Ts
        A[0, 0], B[0], C[0] = 1.0, ki_ts, 1.0
        D = v[0] + ki_ts
        c = (v[2::2] + 1j * v[3::2]) * Ts
        for k in range(m):
            i = 1 + 2 * k
            p = self.p[k]
            A[i: i + 2, i: i + 2] = [[p.real, -p.imag], [p.imag, p.real]]
            B[i] = 1.0
            cp = c[k] * p
            C[i], C[i + 1] = 2 * cp.real, -2 * cp.imag
            D += 2 * c[k].real
        return A, B, C, D

    def settings(self, theta: np.ndarray, antiwindup: bool = True) -> ControllerSettings:
        """The :class:`ControllerSettings` of ``theta`` (PI + terms, no damping loop)."""
        v = theta * self.scale
        c = v[2::2] + 1j * v[3::2]
        terms = tuple(Term(freq_hz=float(f), gain=float(abs(ck)), zeta=float(z),
                           phase_deg=float(np.rad2deg(np.angle(ck))))
                      for f, z, ck in zip(self.freq, self.zeta, c, strict=True) if abs(ck) > 0)
        return ControllerSettings(kp=float(v[0]), ki=float(max(v[1], 0.0)), damping="none",
                                  terms=terms, antiwindup=antiwindup)


# ----- the design model, per axis, without expm ---------------------------------------------------

@dataclass(frozen=True)
class _Siso:
    """One axis of a modal model under ZOH: the modes that axis drives and sees (exact, closed form)."""

    Ad: np.ndarray  # (m, 2, 2)
    Bd: np.ndarray  # (m, 2)
    r: np.ndarray  # (m,) c_k b_k of the axis
    d: float  # residual compliance, answers to the held input
    Ts: float

    @classmethod
    def of(cls, model: ModalModel, Ts: float, ax: int) -> _Siso:
        r_all = model.c[ax] * model.b[:, ax]
        keep = np.abs(r_all) > 1e-9 * np.abs(r_all).max()
        w, z = model.omega_rad_s[keep], model.zeta[keep]
        wd = w * np.sqrt(1 - z**2)
        e, c, sn = np.exp(-z * w * Ts), np.cos(wd * Ts), np.sin(wd * Ts) / wd
        Ad = np.empty((w.size, 2, 2))
        Ad[:, 0, 0], Ad[:, 0, 1] = e * (c + z * w * sn), e * sn
        Ad[:, 1, 0], Ad[:, 1, 1] = -e * w * w * sn, e * (c - z * w * sn)
        Bd = np.stack([(1 - Ad[:, 1, 1] - 2 * z * w * Ad[:, 0, 1]) / w**2, Ad[:, 0, 1]], axis=1)
        return cls(Ad, Bd, r_all[keep], float(model.d_static[ax, ax]), Ts)

    def loop_frf(self, f: np.ndarray | None, zi: np.ndarray | None = None) -> np.ndarray:
        """``G(z) z^-1`` (the computational delay included) at ``f`` (what :func:`.tuning.axis_response`
        gives, over z); ``zi = exp(-j 2 pi f Ts)`` when the caller has it."""
        if zi is None:
            zi = np.exp(-2j * np.pi * np.asarray(f, float) * self.Ts)
        zi2 = zi * zi
        out = np.full(zi.shape, self.d, complex)
        out *= zi
        for (a00, a01), (a10, a11), (b0, b1), r in zip(self.Ad[:, 0], self.Ad[:, 1], self.Bd, self.r,
                                                      strict=True):
            # x(z)/F(z) = (b0 z^-1 + (a01 b1 - a11 b0) z^-2) / (1 - tr z^-1 + det z^-2)
            num = b0 * zi + (a01 * b1 - a11 * b0) * zi2
            den = 1.0 - (a00 + a11) * zi + (a00 * a11 - a01 * a10) * zi2
            num /= den
            num *= r
            out += num
        out *= zi
        return out

    def rho(self, Ak: np.ndarray, Bk: np.ndarray, Ck: np.ndarray, Dk: float) -> float:
        """Spectral radius of this axis's discrete loop (plant, held input, controller, delay)."""
        m = self.r.size
        n = 2 * m + 1
        nc = Ak.shape[0]
        N = n + nc + 1
        A = np.zeros((N, N))
        Cp = np.zeros(n)
        for k in range(m):
            A[2 * k: 2 * k + 2, 2 * k: 2 * k + 2] = self.Ad[k]
            A[2 * k: 2 * k + 2, N - 1] = self.Bd[k]  # modal force b_k u: r_k = c_k b_k goes to C
            Cp[2 * k] = self.r[k]
        A[n - 1, N - 1] = 1.0  # the held input, seen through d
        Cp[n - 1] = self.d
        A[n: n + nc, :n] = -np.outer(Bk, Cp)
        A[n: n + nc, n: n + nc] = Ak
        A[N - 1, :n] = -Dk * Cp
        A[N - 1, n: n + nc] = Ck
        return float(np.max(np.abs(np.linalg.eigvals(A))))


def _sisos(models: list[ModalModel], Ts: float) -> list[_Siso]:
    """Each model's axes (y only where it differs from x: the loop runs one controller on both)."""
    out = []
    for m in models:
        sx, sy = _Siso.of(m, Ts, 0), _Siso.of(m, Ts, 1)
        same = (sx.r.shape == sy.r.shape and np.allclose(sx.r, sy.r, rtol=1e-6) and np.allclose(
            sx.Ad, sy.Ad, rtol=1e-9, atol=1e-12) and np.isclose(sx.d, sy.d, rtol=1e-6))
        out += [sx] if same else [sx, sy]
    return out


def _grid(model: ModalModel, Ts: float, harmonics: np.ndarray, lobe: float, span: float, n_log: int,
          n_mode: int, n_harm: int, f_lo: float) -> np.ndarray:
    nyq = 0.5 / Ts
    f = [np.geomspace(f_lo, 0.995 * nyq, n_log)]
    f1 = float(model.f_hz[0])
    f.append(np.geomspace(0.1 * f1, min(8 * f1, 0.995 * nyq), n_log))  # where the loop has gain
    r = np.abs(model.c[0] * model.b[:, 0]) + np.abs(model.c[1] * model.b[:, 1])
    modes = model.f_hz[r > 1e-9 * r.max()]
    for fk in modes[modes * (1 - span) < nyq]:
        f.append(np.linspace((1 - span) * fk, min((1 + span) * fk, 0.995 * nyq), n_mode))
    off = np.geomspace(0.01, 4.0, n_harm) * lobe
    for h in harmonics:
        f.append(h + off)
        f.append(h - off)
    hs = np.sort(np.concatenate([[0.0], harmonics]))
    for a, b in zip(hs[:-1], hs[1:], strict=True):  # between resonators, where |S| bulges
        f.append(np.linspace(a, b, n_harm + 2)[1:-1])
    f = np.unique(np.concatenate(f))
    f = f[(f >= f_lo) & (f < 0.999 * nyq)]
    # never on a resonator pole
    for h in harmonics:
        f = f[np.abs(f - h) > 1e-3 * lobe]
    return f


def _bin_weights(f_grid: np.ndarray, f_bins: np.ndarray, power: np.ndarray) -> np.ndarray:
    """Each FFT bin's power onto its nearest grid frequency (in log frequency)."""
    lg, lb = np.log(f_grid), np.log(np.maximum(f_bins, f_grid[0]))
    i = np.clip(np.searchsorted(lg, lb), 1, lg.size - 1)
    i -= (lb - lg[i - 1]) < (lg[i] - lb)
    return np.bincount(i, weights=power, minlength=f_grid.size)


@dataclass
class _Problem:
    basis: Basis
    f: np.ndarray  # LP grid
    Phi: np.ndarray
    G_perf: list[np.ndarray]
    G_stab: list[np.ndarray]
    w: np.ndarray  # weight per grid frequency (sums to 1)
    f_fine: np.ndarray
    Phi_fine: np.ndarray
    G_perf_fine: list[np.ndarray]
    G_stab_fine: list[np.ndarray]
    stab_models: list[ModalModel]
    perf_models: list[ModalModel]
    ms_max: float
    k_max: float
    harm_index: np.ndarray  # basis parameter index of each resonator's Re c
    harm_T: Any = None  # theta -> the loop each resonator sees, G / (1 + G K_rest), at its frequency
    plants_perf: Any = None  # f -> the frequency family's G z^-1 at f (for cutting planes)
    plants_stab: Any = None
    G0_loop: float = 0.0  # static gain of the loop model


# ----- the design -------------------------------------------------------------------------------

@dataclass
class AutoDesign:
    """A designed controller and what it promises on the design model's family."""

    settings: ControllerSettings
    rate_hz: float
    s_max: float  # max |S| on the frequency family (fine grid)
    spectral_radius: float  # worst over the stability family (21 points are checked in the tests)
    predicted: dict[str, dict[str, float]]  # worst error fraction: family, coupling
    harmonics: list[float]
    design_s: float
    key: str
    cached: bool = False
    features: dict[str, Any] | None = None
    auto_settings: AutoSettings | None = None  # the set it was designed for (resolved), not in its JSON

    def to_json(self) -> dict[str, Any]:
        return {"settings": dataclasses.asdict(self.settings), "rate_hz": self.rate_hz, "s_max": self.s_max,
                "spectral_radius": self.spectral_radius, "predicted": self.predicted,
                "harmonics": self.harmonics, "design_s": self.design_s, "key": self.key,
                "features": self.features, "version": DESIGN_VERSION}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> AutoDesign:
        s = dict(d["settings"])
        for k in ("auto", "ppf", "velocity", "notch"):
            s.pop(k, None)
        terms = tuple(Term(**t) for t in s.pop("terms"))
        settings = ControllerSettings(**s, terms=terms)
        return cls(settings, d["rate_hz"], d["s_max"], d["spectral_radius"], d["predicted"],
                   d["harmonics"], d["design_s"], d["key"], True, d.get("features"))


@dataclass
class _Channels:
    """The errors the loop must remove, in the frequency domain (zero-padded past the job's end by
    ``pad_s`` so that what rings on after it does not wrap onto its start)."""

    nfft: int
    fr: np.ndarray  # bin frequencies (fr[0] nudged off 0: S there is an integrator's 0, not 0/0)
    family: list[np.ndarray]  # spectra of w_ref - P_(d,g) u_ff per corner (d, g) and axis (x, y)
    corners: list[tuple[float, float]]
    coupling: list[np.ndarray]  # per axis, the other axis's reference (mean removed)
    offset: np.ndarray  # (N, 2) w_des - w_ref: what the run measures on top of the loop's error
    active: np.ndarray
    N: int
    loops: list[np.ndarray]  # G z^-1 per corner and axis, on fr

    @classmethod
    def of(cls, model: ModalModel, Ts: float, table: Any, mode: str, auto: AutoSettings,
           pad_s: float) -> _Channels:
        N = table.t.size
        nfft = 1 << int(np.ceil(np.log2(N + pad_s / Ts)))
        fr = np.fft.rfftfreq(nfft, Ts)
        fr[0] = 1e-3 * fr[1]
        z = np.exp(2j * np.pi * fr * Ts)
        u, g = auto.uncertainty, auto.gain_uncertainty
        if mode == "feedback":  # the loop tracks the raster alone
            ref, U = table.w_des, None
            corners = [(0.0, 0.0)]
        else:
            ref, U = table.w_ref, [np.fft.rfft(table.u_ff[:, ax], nfft) for ax in range(2)]
            corners = [(d, gg) for d in (-u, u) for gg in (-g, g)]
        R = [np.fft.rfft(ref[:, ax], nfft) for ax in range(2)]
        fam, loops = [], []
        for d, gg in corners:
            sisos = _sisos([scaled_model(model, d, gg)], Ts)
            for ax in range(2):
                L = sisos[min(ax, len(sisos) - 1)].loop_frf(fr)  # G z^-1 (y: x's when the same)
                loops.append(L)
                fam.append(R[ax] if U is None else R[ax] - L * z * U[ax])
        coupling = [np.fft.rfft(ref[:, 1 - ax] - ref[:, 1 - ax].mean(), nfft) for ax in range(2)]
        off = table.w_des - table.w_ref if mode != "feedback" else np.zeros_like(table.w_des)
        return cls(nfft, fr, fam, corners, coupling, off, np.asarray(table.active, bool), N, loops)

    def groups(self) -> list[np.ndarray]:
        """Power spectra of the four error groups (family x, family y, coupling x, coupling y),
        each channel normalised, each group summing to 1 (an empty group: zeros)."""
        fam = [self.family[i::2] for i in range(2)]
        out = []
        for chans in fam + [[c] for c in self.coupling]:
            P = np.zeros(self.fr.size)
            for E in chans:
                p = np.abs(E) ** 2
                if p.sum() > 0:
                    P += p / p.sum()
            out.append(P / P.sum() if P.sum() > 0 else P)
        return out

    def power(self) -> np.ndarray:
        """The groups' power spectra, summed and normalised."""
        P = sum(self.groups())
        return P / max(P.sum(), 1e-300)


def _choose_harmonics(fr: np.ndarray, P: np.ndarray, f_fast: float, lobe: float, n_max: int,
                      f_max: float) -> np.ndarray:
    """The ``n_max`` harmonics of ``f_fast`` below ``f_max`` that carry the most power (±lobe)."""
    ks = np.arange(1, int(f_max / f_fast) + 1)
    if n_max == 0 or ks.size == 0:
        return np.zeros(0)
    cum = np.concatenate([[0.0], np.cumsum(P)])
    e = np.array([cum[np.searchsorted(fr, k * f_fast + lobe)] - cum[np.searchsorted(fr, k * f_fast - lobe)]
                  for k in ks])
    keep = ks[np.argsort(-e)[:n_max]]
    keep = keep[e[keep - 1] > 1e-5]
    return np.sort(keep * f_fast).astype(float)


def _closed_loop_rho(sisos: list[_Siso], basis: Basis, theta: np.ndarray) -> float:
    """The worst spectral radius over ``sisos`` (unused terms and an unused integrator left out:
    they are poles of nothing)."""
    A, B, C, D = basis.ss(theta)
    v = theta * basis.scale
    keep = [0] if v[1] > 0 else []
    for k in range(basis.freq.size):
        if v[2 + 2 * k] != 0 or v[3 + 2 * k] != 0:
            keep += [1 + 2 * k, 2 + 2 * k]
    keep = np.array(keep, int)
    A, B, C = A[np.ix_(keep, keep)], B[keep], C[keep]
    return max(S.rho(A, B, C, D) for S in sisos)


def _lp_step(P: _Problem, theta: np.ndarray, free: np.ndarray, weights: np.ndarray,
             sigma_min: float | None, extra_f: np.ndarray | None = None) -> np.ndarray | None:
    """One linear programme around ``theta``; ``None`` when HiGHS gives no answer."""
    from scipy.optimize import linprog

    B = P.basis
    f, Phi = P.f, P.Phi
    G_perf, G_stab = P.G_perf, P.G_stab
    if extra_f is not None and extra_f.size:
        f = np.concatenate([f, extra_f])
        Phi = np.vstack([Phi, B.response(extra_f)])
        G_perf = [np.concatenate([g, gf]) for g, gf in zip(G_perf, P.plants_perf(extra_f), strict=True)]
        G_stab = [np.concatenate([g, gf]) for g, gf in zip(G_stab, P.plants_stab(extra_f), strict=True)]
        weights = np.concatenate([weights, np.zeros(extra_f.size)])
    forced = np.zeros(f.size, bool)
    forced[P.f.size:] = True
    fr = np.flatnonzero(free)
    nv = fr.size
    sel = np.flatnonzero(weights > 0)
    na = sel.size
    wn = weights[sel] / weights[sel].sum()
    Kc = Phi @ theta
    Kfix = Phi[:, ~free] @ theta[~free]
    Pf = Phi[:, fr]
    rows, rhs = [], []
    nvar = nv + 2 * na + 1  # theta, u, s, and tau: how far below their bounds the |1 + L| rows may be

    def pad(M: np.ndarray) -> np.ndarray:
        return np.hstack([M, np.zeros((M.shape[0], 2 * na + 1))])

    tau_c = 0.0

    lin_perf = []
    for i, G in enumerate(G_perf + G_stab):
        q = 1 + G * Kc
        aq = np.abs(q)
        Mx = (G[:, None] * Pf * np.conj(q)[:, None]).real / aq[:, None]
        c0 = ((1 + G * Kfix) * np.conj(q)).real / aq
        perf = i < len(G_perf)
        # hard: |S| <= ms_max (3 % inside, so that it holds between grid points and at the static
        # gain's lower end too) or, on the stability family, |1 + L| >= STAB_BOUND; never above
        # |1 + L| now (theta stays feasible)
        hard = np.minimum(1 / (0.97 * P.ms_max) if perf else STAB_BOUND, 0.999 * aq)
        # far from its bound a row rarely binds in one step: the fine grid's cutting planes (always
        # rows) catch those that would
        near = (aq < ROW_FACTOR * hard) | forced
        rows.append(pad(-Mx[near]))
        rhs.append((c0 - hard)[near])
        # soft: the damping bound |1 + L| >= |G| / (ps_max G0), as l_i >= (1 - tau) bound with
        # tau >= 0 paid for in the cost and no larger than theta needs: the LP closes in on it
        ps = np.abs(G) / (PS_MAX * P.G0_loop)
        on = (ps > hard) & ((aq < ROW_FACTOR * ps) | forced)
        if on.any():
            tau_c = max(tau_c, float(np.max(1 - aq[on] / ps[on])))
            M = pad(-Mx[on])
            M[:, -1] = -ps[on]
            rows.append(M)
            rhs.append(c0[on] - ps[on])
        if i < len(G_perf):
            lin_perf.append((Mx[sel], c0[sel]))
    eye = np.eye(na)
    for Mx, c0 in lin_perf:  # u_f <= l_i(f): u is the worst model's lower bound of |1 + L|
        rows.append(np.hstack([-Mx, eye, np.zeros((na, na + 1))]))
        rhs.append(c0)
    lc = np.min([np.abs(1 + G[sel] * Kc[sel]) for G in G_perf], axis=0)
    for cut in (0.7, 1.0, 1.8):  # s_f >= 1/u_f^2, by its tangents at cut * lc
        a = cut * lc
        rows.append(np.hstack([np.zeros((na, nv)), -np.diag(2 / a**3), -eye, np.zeros((na, 1))]))
        rhs.append(-3 / a**2)
    hi = np.flatnonzero(P.f >= 1.5 * B.f1)[::6]
    ndir = 6
    for m in range(ndir):  # |K| G0 <= k_max: inside the octagon
        a = np.exp(-2j * np.pi * m / ndir)
        rows.append(pad((Pf[hi] * a).real * B.G0))
        rhs.append(np.maximum(P.k_max * np.cos(np.pi / ndir), (Kc[hi] * a).real * B.G0 * 1.0001)
                   - (Kfix[hi] * a).real * B.G0)
    if sigma_min is not None:
        T = P.harm_T(theta)
        for k, j in enumerate(P.harm_index):
            if not (free[j] and free[j + 1]):
                continue
            row = np.zeros(nvar)
            jj = int(np.searchsorted(fr, j))
            row[jj], row[jj + 1] = -T[k].real * B.scale[j], T[k].imag * B.scale[j + 1]
            cur = theta[j] * B.scale[j] * T[k].real - theta[j + 1] * B.scale[j + 1] * T[k].imag
            rows.append(row[None, :])
            # at least sigma_min, or no slower than now (theta stays feasible: the estimate from the
            # last loop may be off; the eigenvalues decide)
            target = max(sigma_min, min(2 * sigma_min, 0.7 * cur))
            rhs.append(np.array([-min(target, cur - 1e-3 * abs(cur))]))
    from scipy import sparse

    if free[0] and free[1] and theta[1] > 0 and KI_CORNER > 0:
        # the integrator's corner ki / kp at least KI_CORNER f1, so that it acts within a line (a
        # ramp, the staircase that the x-y coupling carries into y, leaves a constant error, not a
        # growing one): a kp - ki <= 0, or no worse than now
        a = 2 * np.pi * KI_CORNER * B.f1
        row = np.zeros(nvar)
        j0, j1 = int(np.searchsorted(fr, 0)), int(np.searchsorted(fr, 1))
        row[j0], row[j1] = a * B.scale[0], -B.scale[1]
        cur = a * B.scale[0] * theta[0] - B.scale[1] * theta[1]
        rows.append(row[None, :])
        rhs.append(np.array([max(0.0, cur)]))
    A_ub = sparse.csr_matrix(np.vstack(rows))
    b_ub = np.concatenate(rhs)
    cost = np.concatenate([np.zeros(nv + na), wn, [W_TAU]])
    bounds = [(None, None)] * nv + [(0.5 * v, 3.0 * v) for v in lc] + [(0, None)] * na + [(0.0, tau_c + 1e-9)]
    if free[1]:  # an integrator (creep, drift, a gain error): at least KI_MIN_G0 once it is there
        ki_lo = min(KI_MIN_G0 / (2 * np.pi * B.f1), theta[1]) if theta[1] > 0 else 0.0
        bounds[int(np.searchsorted(fr, 1))] = (ki_lo, None)
    if _DUMP is not None:
        _DUMP.append((cost, A_ub, b_ub, bounds))
    t0 = time.perf_counter()
    r = linprog(cost, A_ub=A_ub, b_ub=b_ub, bounds=bounds, method="highs-ds",
                options={"time_limit": 2.0, "presolve": False})
    log.debug("design LP: %d x %d, %d iterations, %.0f ms", A_ub.shape[0], A_ub.shape[1], r.nit,
              1e3 * (time.perf_counter() - t0))
    if r.status != 0 or r.x is None:
        log.debug("design LP: %s", r.message)
        return None
    out = theta.copy()
    out[fr] = r.x[:nv]
    return out


def _group_costs(P: _Problem, theta: np.ndarray, groups: np.ndarray) -> np.ndarray:
    """Each group's ``sum_f W(f) max_i |S_i(f)|^2`` (its mean squared error fraction)."""
    K = P.Phi @ theta
    s2 = np.max([1 / np.abs(1 + G * K) ** 2 for G in P.G_perf], axis=0)
    return groups @ s2 + 1e-12


def _fine_check(P: _Problem, theta: np.ndarray, theta_c: np.ndarray) -> tuple[float, np.ndarray]:
    """``(max |S| on the frequency family, frequencies where a bound fails)`` on the fine grid."""
    K = P.Phi_fine @ theta
    Kc = P.Phi_fine @ theta_c
    bad = []
    smax = 0.0
    for i, G in enumerate(P.G_perf_fine + P.G_stab_fine):
        perf = i < len(P.G_perf_fine)
        q = 1 + G * K
        qc = 1 + G * Kc
        if perf:
            smax = max(smax, float(np.max(1 / np.abs(q))))
        lim = np.minimum(1 / P.ms_max if perf else 0.98 * STAB_BOUND, 0.999 * np.abs(qc))
        bad.append(P.f_fine[((q * np.conj(qc)).real <= 0) | (np.abs(q) < lim)])
    bad = np.unique(np.concatenate(bad)) if bad else np.zeros(0)
    if bad.size > 24:  # the worst few of each cluster are enough as cutting planes
        bad = bad[np.linspace(0, bad.size - 1, 24).astype(int)]
    return smax, bad


def _iterate(P: _Problem, theta: np.ndarray, free: np.ndarray, groups: np.ndarray, iters: int,
             sigma_min: float | None, rho_max: float, check_models: list[_Siso]) -> np.ndarray:
    """Sequential LPs from a verified ``theta``; returns the best iterate whose closed loops all
    have a spectral radius below ``rho_max`` on ``check_models``.

    ``groups`` (G, F): the weights of G error groups on the grid. The cost is the worst group's
    mean squared error fraction; each LP minimises the groups' sum weighted by their last value
    (multiplicative weights towards the minimax)."""
    groups = np.atleast_2d(groups)
    J = _group_costs(P, theta, groups)
    best, best_cost = theta, float(J.max())
    weights = (J / J.sum()) @ groups
    extra = np.zeros(0)
    for it in range(iters):
        cand = None
        for rnd in range(CUT_ROUNDS + 1):  # cutting planes: re-solve with what a finer grid flags
            step = _lp_step(P, theta, free, weights, sigma_min, extra)
            if step is None:
                break
            for _ in range(3 if rnd == CUT_ROUNDS else 1):  # the last round: halve the step too
                smax_f, bad = _fine_check(P, step, theta)
                if bad.size == 0:
                    cand = step
                    break
                log.debug("design: cutting planes at %d frequencies (|S| max %.3f): %s", bad.size, smax_f,
                          np.array2string(bad[:8], precision=1))
                extra = np.unique(np.concatenate([extra, bad]))
                step = 0.5 * (step + theta)
            if cand is not None:
                break
        if cand is None:
            log.debug("design: iteration %d found no better controller", it)
            break
        for _ in range(4):  # the eigenvalues have the last word; halve back towards theta if need be
            rho = _closed_loop_rho(check_models, P.basis, cand)
            if rho < rho_max:
                break
            cand = 0.5 * (cand + theta)
        else:
            log.debug("design: iteration %d unstable on the family (%.7f >= %.7f), stopping", it, rho,
                      rho_max)
            break
        theta = cand
        J = _group_costs(P, theta, groups)
        c = float(J.max())
        weights = (J / J.sum()) @ groups
        log.debug("design: iteration %d cost %.4g (groups %s, spectral radius %.6f)", it, c,
                  np.array2string(J, precision=3), rho)
        if c < best_cost:
            best, best_cost = theta, c
    return best


def _problem(model: ModalModel, Ts: float, auto: AutoSettings, harmonics: np.ndarray, lobe: float,
             f_lo: float) -> _Problem:
    G0 = float(model.static_gain()[0, 0])
    xm = model.modes_of("x")
    f1 = float(model.f_hz[xm[0]]) if xm.size else float(model.f_hz[0])
    terms = [(float(h), 0.0) for h in harmonics] + shaping_poles(f1, Ts)
    B = Basis(Ts, G0, f1, terms)
    span = auto.stability_range + 0.02
    f = _grid(model, Ts, harmonics, lobe, span, 80, 21, 5, f_lo)
    f_fine = _grid(model, Ts, harmonics, lobe, span, 2500, 161, 30, f_lo)
    u, g, sr = auto.uncertainty, auto.gain_uncertainty, auto.stability_range
    # the LP's rows: the static gain's upper end (the larger loop gain); the fine grid checks both
    # ends: a 0.5 % gain moves |S| by 0.5 % |T|, inside the LP's margin where |T| < 6
    perf = [scaled_model(model, d, g) for d in (-u, 0.0, u)]
    stab = [scaled_model(model, d, g) for d in (-sr, sr)]
    perf_all = [scaled_model(model, d, gg) for d in (-u, 0.0, u) for gg in (-g, g)]
    stab_all = [scaled_model(model, d, gg) for d in (-sr, sr) for gg in (-g, g)]

    def plants(models, ff):
        return [S.loop_frf(ff) for S in _sisos(models, Ts)]

    P = _Problem(B, f, B.response(f), plants(perf, f), plants(stab, f), np.zeros(f.size), f_fine,
                 B.response(f_fine), plants(perf_all, f_fine), plants(stab_all, f_fine), stab, perf,
                 auto.ms_max, auto.k_max, 2 + 2 * np.arange(harmonics.size))
    P.plants_perf = lambda ff: plants(perf, ff)
    P.plants_stab = lambda ff: plants(stab, ff)
    G_h = plants([model], harmonics)[0] if harmonics.size else np.zeros(0)
    with np.errstate(divide="ignore", invalid="ignore"):
        Phi_h = B.response(harmonics)  # each resonator's own columns are infinite at its frequency

    def harm_T(theta: np.ndarray) -> np.ndarray:
        """The loop each resonator sees, ``G / (1 + G K_rest)`` at its frequency (K without it)."""
        out = np.empty(harmonics.size, complex)
        for k in range(harmonics.size):
            mask = np.ones(B.n, bool)
            mask[2 + 2 * k: 4 + 2 * k] = False
            K = Phi_h[k, mask] @ theta[mask]
            out[k] = G_h[k] / (1 + G_h[k] * K)
        return out

    P.harm_T = harm_T
    P.G0_loop = float(_Siso.of(model, Ts, 0).loop_frf(np.array([1e-3])).real[0])
    return P


def _base_weights(P: _Problem) -> np.ndarray:
    """The per-rate base's cost: where model errors put their disturbance (0.3–1.6 f1), and below."""
    f1 = P.basis.f1
    w = np.where((P.f >= 0.3 * f1) & (P.f <= 1.6 * f1), 1.0, 0.0) + np.where(P.f < 0.3 * f1, 0.2, 0.0)
    w *= np.gradient(np.log(P.f))
    w[np.argsort(-w)[MAX_ACTIVE:]] = 0.0
    return w / w.sum()


def _plugin(P: _Problem, theta: np.ndarray, check_models: list[_Siso], rho_max: float) -> np.ndarray:
    """The integrator and the resonators joined to a base, each with the gain that makes its own
    closed-loop pole decay at ``sigma`` on the design model: ``c = sigma exp(-j arg T) / |T|``,
    ``T`` the loop it sees (``ki = sigma / T(0)`` for the integrator). ``sigma`` is tried from
    twice the least allowed up (too slow) and down (too strong) until every closed loop of
    ``check_models`` stays below ``rho_max``; what cannot join stays out."""
    B = P.basis
    G0 = P.G0_loop
    floor = (1.0 - rho_max) / B.Ts  # rad/s
    for fac in (3.0, 6.0, 1.5, 12.0, 1.2, 24.0):
        sigma = fac * floor
        th = theta.copy()
        cols = [0] + list(range(2 + 2 * P.harm_index.size, B.n))  # kp and shaping: K(0) without ki
        K0 = B.response(np.array([1e-3]))[0, cols] @ theta[cols]
        T0 = G0 / (1 + G0 * K0.real)
        if T0 > 0 and theta[1] * B.scale[1] * T0 < sigma:  # the base's integrator, or one converging at sigma
            th[1] = sigma / T0 / B.scale[1]
        T = P.harm_T(th)
        for k, j in enumerate(P.harm_index):
            c = sigma * np.exp(-1j * np.angle(T[k])) / abs(T[k])
            th[j], th[j + 1] = c.real / B.scale[j], c.imag / B.scale[j + 1]
        rho = _closed_loop_rho(check_models, B, th)
        log.debug("design: start with sigma %.3g rad/s: spectral radius %.7f", sigma, rho)
        if rho < rho_max:
            return th
    log.debug("design: the integrator and resonators could not join the base")
    return theta


def _prune(P: _Problem, theta: np.ndarray, groups: np.ndarray, T_scan: float, check_models: list[_Siso],
           rho_max: float) -> np.ndarray:
    """Resonators too slow to converge within the scan (decay rate x scan < PRUNE_BELOW) left
    out, when the bounds still hold and the cost grows by less than 2 %: each costs the loop two
    states every tick and does next to nothing in that time."""
    T = P.harm_T(theta)
    B = P.basis
    out = theta.copy()
    for k, j in enumerate(P.harm_index):
        c = (theta[j] * B.scale[j]) + 1j * (theta[j + 1] * B.scale[j + 1])
        if (c * T[k]).real * T_scan < PRUNE_BELOW:
            out[j: j + 2] = 0.0
    if np.array_equal(out, theta):
        return theta
    smax, bad = _fine_check(P, out, out)
    if (bad.size or _closed_loop_rho(check_models, B, out) >= rho_max
            or _group_costs(P, out, groups).max() > 1.02 * _group_costs(P, theta, groups).max()):
        return theta
    log.debug("design: %d slow resonators left out", int(np.sum(out[P.harm_index] != theta[P.harm_index])))
    return out


def _base(model: ModalModel, Ts: float, auto: AutoSettings, stab_check: list[_Siso]) -> np.ndarray:
    """The rate's base, ``[kp, ki, shaping terms...]``, whatever the job (no resonators): PI +
    shaping from a gentle integrator alone (the paper's PI is stable up to ki G0 ~ 57 rad/s; the
    LP keeps the integrator's pole, so it must be there from the start)."""
    P = _problem(model, Ts, auto, np.zeros(0), 1.0, 1.0)
    free = np.ones(P.basis.n, bool)
    th0 = np.zeros(P.basis.n)
    th0[1] = KI_START_G0 / (2 * np.pi * P.basis.f1)
    # every pole of the base's loops decays at BASE_FLOOR_HZ at least, so that the resonators
    # have room to join
    rho_base = 1.0 - 2 * np.pi * BASE_FLOOR_HZ * Ts
    return _iterate(P, th0, free, _base_weights(P), BASE_ITERS, None, rho_base, stab_check)


def design_controller(model: ModalModel, Ts: float, table: Any, mode: str = "2dof",
                      auto: AutoSettings | None = None, antiwindup: bool = True,
                      base: np.ndarray | None = None) -> tuple[AutoDesign, np.ndarray]:
    """Design the controller for one planned job (see the module docstring); no cache.

    Parameters
    ----------
    model : the design model as the loop sees it (``with_input_gain(dac.amp_gain)``).
    Ts : the job's period.
    table : its feedforward table, planned on the design model.
    mode : ``2dof`` or ``feedback``.
    auto : bounds and structure.
    antiwindup : the scanner's ``controller.antiwindup``.
    base : the per-rate base (shaping terms), when known; designed here otherwise.

    Returns
    -------
    (AutoDesign, base) : the design (``key`` empty) and the per-rate base's parameters.
    """
    t0 = time.perf_counter()
    auto = resolve_auto(auto or AutoSettings(), model)
    rate = 1.0 / Ts
    ch = _Channels.of(model, Ts, table, mode, auto, PAD_S)
    N = ch.N
    fr, Pw = ch.fr, ch.power()
    line_s = float(table.meta["line_s"])
    f_fast = 0.5 / line_s
    T_scan = line_s * int(table.meta["lines"])
    lobe = 1.0 / T_scan
    xm = model.modes_of("x")
    f1 = float(model.f_hz[xm[0]]) if xm.size else float(model.f_hz[0])
    harmonics = _choose_harmonics(fr, Pw, f_fast, 2 * lobe, auto.harmonics, min(3.0 * f1, 0.2 * rate))
    f_lo = min(1.0, 0.5 / (N * Ts))
    P = _problem(model, Ts, auto, harmonics, lobe, f_lo)
    stab_check = _sisos([scaled_model(model, d, auto.gain_uncertainty)
                         for d in np.linspace(-auto.stability_range, auto.stability_range, 5)], Ts)
    nb_h = 2 + 2 * harmonics.size
    n_shape = P.basis.n - nb_h
    if base is None or base.size != n_shape + 2:
        base = _base(model, Ts, auto, stab_check)
    theta = np.zeros(P.basis.n)
    theta[:2] = base[:2]
    theta[nb_h:] = base[2:]
    t_base = time.perf_counter() - t0
    rho_job = 1.0 - 2 * np.pi * SIGMA_FLOOR_HZ * Ts
    theta = _plugin(P, theta, stab_check, rho_job)
    # the cost's frequencies: the largest of the summed weight, and of each group's
    groups = np.array([_bin_weights(P.f, fr, g) for g in ch.groups()])
    P.w = groups.sum(axis=0)
    active = np.zeros(P.f.size, bool)
    for w in [P.w, *groups]:
        keep = np.argsort(-w)
        cs = np.cumsum(w[keep])
        n = min(np.searchsorted(cs, 0.998 * cs[-1]) + 1, MAX_ACTIVE if w is P.w else MAX_ACTIVE // 4)
        active[keep[:n]] = True
    groups[:, ~active] = 0.0
    theta = _iterate(P, theta, np.ones(P.basis.n, bool), groups, JOB_ITERS, 2 * np.pi * SIGMA_MIN_HZ, rho_job,
                     stab_check)
    theta = _prune(P, theta, groups, T_scan, stab_check, rho_job)
    s = P.basis.settings(theta, antiwindup)
    check = _sisos([scaled_model(model, d, g)
                    for d in np.linspace(-auto.stability_range, auto.stability_range, 5)
                    for g in (-auto.gain_uncertainty, auto.gain_uncertainty)], Ts)
    rho = _closed_loop_rho(check, P.basis, theta)
    if rho >= 1.0:
        raise ConfigError("controller.gains", f"auto: the design at {rate:g} Hz is unstable on the "
                          f"family (spectral radius {rho:.6f})")
    K = P.Phi_fine @ theta
    s_max = max(float(np.max(1 / np.abs(1 + S.loop_frf(P.f_fine) * K)))
                for S in _sisos([scaled_model(model, d, g) for d in (-auto.uncertainty, 0.0, auto.uncertainty)
                                 for g in (-auto.gain_uncertainty, auto.gain_uncertainty)], Ts))
    pred = _predict(ch, s, Ts)
    dt = time.perf_counter() - t0
    kept = [t.freq_hz for t in s.terms if t.zeta == 0]
    log.info("auto gains at %g Hz: %d resonators, |S| max %.2f, spectral radius %.6f, predicted error "
             "fraction x %.2f / y %.2f (family), %.2f / %.2f (coupling); designed in %.2f s (base %.2f s)",
             rate, len(kept), s_max, rho, pred["family"]["x"], pred["family"]["y"],
             pred["coupling"]["x"], pred["coupling"]["y"], dt, t_base)
    return AutoDesign(s, rate, s_max, rho, pred, [float(h) for h in kept], dt, ""), base


def predict(model: ModalModel, s: ControllerSettings, Ts: float, table: Any, mode: str = "2dof",
            auto: AutoSettings | None = None) -> dict[str, dict[str, float]]:
    """The worst fraction of the error the loop leaves, per axis, on the design model's family
    (over the active samples, against the desired raster, as the run measures it): ``family``
    (every mode frequency ±uncertainty, static gain ±gain_uncertainty) and ``coupling`` (the
    other axis's raster leaking in, whatever its size). The closed loop is linear and starts at
    rest, so its error is ``S_i`` applied to the error without feedback: computed by FFT, with the
    tail padded past the job.

    Parameters
    ----------
    model : the design model as the loop sees it.
    s : the controller.
    Ts : the period.
    table : the job's table.
    mode : ``2dof`` or ``feedback``.
    auto : the uncertainties (default: ``AutoSettings()``; those left open are the model's,
        :func:`scanctl.feedback.uncertainty.resolve_auto`).
    """
    auto = resolve_auto(auto or AutoSettings(), model)
    return _predict(_Channels.of(model, Ts, table, mode, auto, PAD_S), s, Ts)


def _predict(ch: _Channels, s: ControllerSettings, Ts: float) -> dict[str, dict[str, float]]:
    K = _response_fast(s, Ts, ch.fr)
    act, N = ch.active, ch.N
    worst = {"family": {"x": 0.0, "y": 0.0}, "coupling": {"x": 0.0, "y": 0.0}}
    for k in range(len(ch.corners)):
        for ax, name in enumerate("xy"):
            S = 1 / (1 + ch.loops[2 * k + ax] * K)
            E0 = ch.family[2 * k + ax]
            e0 = np.fft.irfft(E0, ch.nfft)[:N] + ch.offset[:, ax]
            e = np.fft.irfft(S * E0, ch.nfft)[:N] + ch.offset[:, ax]
            r0 = np.sqrt(np.mean(e0[act] ** 2))
            if r0 > 0:
                worst["family"][name] = max(worst["family"][name], float(np.sqrt(np.mean(e[act] ** 2)) / r0))
            if k == 0:
                c0 = np.fft.irfft(ch.coupling[ax], ch.nfft)[:N]
                c = np.fft.irfft(S * ch.coupling[ax], ch.nfft)[:N]
                rc = np.sqrt(np.mean(c0[act] ** 2))
                worst["coupling"][name] = float(np.sqrt(np.mean(c[act] ** 2)) / rc) if rc > 0 else 0.0
    return worst


def _response_fast(s: ControllerSettings, Ts: float, f: np.ndarray) -> np.ndarray:
    """``K(e^{j w Ts})`` of a PI + terms controller (no damping loop), term by term, in place."""
    from scanctl.feedback.tuning import controller_response

    if s.damping != "none" or s.notch.freq_hz > 0:
        return controller_response(s, Ts, f)
    zi = np.exp(-2j * np.pi * f * Ts)
    with np.errstate(divide="ignore", invalid="ignore"):
        K = 1.0 - zi
        np.divide(s.ki * Ts, K, out=K)  # ki Ts z / (z - 1)
        K += s.kp
        for t in s.terms:
            w = 2 * np.pi * t.freq_hz
            p = np.exp(w * (-t.zeta + 1j * np.sqrt(1 - t.zeta**2)) * Ts)
            c = t.residue * Ts
            for pp, cc in ((p, c), (np.conj(p), np.conj(c))):  # c z / (z - p) = c / (1 - p z^-1)
                den = 1.0 - pp * zi
                np.divide(cc, den, out=den)
                K += den
    return np.where(np.isfinite(K), K, 1e300)  # on a pole: S = 0


def _load(path: Path) -> AutoDesign | None:
    try:
        d = AutoDesign.from_json(json.loads(path.read_text()))
    except (OSError, ValueError, KeyError, TypeError) as exc:
        log.warning("design cache entry %s unreadable (%s): designing again", path, exc)
        return None
    return d


def controller_for(controller: ControllerSettings, model: ModalModel, Ts: float, table: Any,
                   mode: str, model_hash: str, amp_gain: float = 1.0, cache: bool = True
                   ) -> tuple[ControllerSettings, AutoDesign | None]:
    """The controller a job runs: ``controller`` itself when its gains are fixed, else the
    design for this job (from the cache when it was designed before).

    Parameters
    ----------
    controller : the scanner's ``controller`` section.
    model : the design model as the loop sees it (``with_input_gain(amp_gain)``).
    Ts : the job's period.
    table : the job's table, planned on the design model.
    mode : the job's mode (only ``feedback`` and ``2dof`` close a loop).
    model_hash : the design model's hash (the cache key's).
    amp_gain : ``dac.amp_gain`` (in the key).
    cache : read and write ``$SCANCTL_CACHE/designs``.
    """
    if not controller.is_auto:
        return controller, None
    mode = "feedback" if mode == "feedback" else "2dof"
    feats = features_of(table, mode)
    rate = 1.0 / Ts
    auto = resolve_auto(controller.auto, model)  # the set: the job's, else the design model's (in the key)
    key = design_key(model_hash, rate, amp_gain, auto, feats)
    path = design_dir() / f"{key}.json"
    t0 = time.perf_counter()
    if cache and path.is_file():
        d = _load(path)
        if d is not None and d.key == key:
            d.settings = dataclasses.replace(d.settings, antiwindup=controller.antiwindup)
            d.auto_settings = auto
            log.info("auto gains from the cache (%s, %.1f ms)", path.name, 1e3 * (time.perf_counter() - t0))
            return d.settings, d
    base = None
    base_path = design_dir() / f"base-{design_key(model_hash, rate, amp_gain, auto, None)}.json"
    if cache and base_path.is_file():
        try:
            base = np.array(json.loads(base_path.read_text())["theta"], float)
        except (OSError, ValueError, KeyError, TypeError):
            base = None
    d, base_theta = design_controller(model, Ts, table, mode, auto, controller.antiwindup, base)
    d.key, d.features, d.auto_settings = key, feats.as_dict(), auto
    if cache:
        atomic_write(path, lambda fh: fh.write(json.dumps(d.to_json(), indent=1).encode()))
        if base is None:
            blob = {"theta": [float(v) for v in base_theta], "rate_hz": rate, "version": DESIGN_VERSION}
            atomic_write(base_path, lambda fh: fh.write(json.dumps(blob).encode()))
    return d.settings, d
