"""The errors the loop must remove, for one planned job, in the frequency domain.

In the 2DOF scheme (paper §4, Fig. 3) the loop sees ``e0 = w_ref - P u_ff`` on a plant ``P`` of
the design model's family (what the feedforward of eq. (13) leaves), or the raster itself in
``feedback`` mode; the closed loop is linear and starts at rest, so the error it leaves is
``e = S e0``, ``S = 1 / (1 + G z^-1 K)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from plant_sim.modal import ModalModel
from scanctl.config.controller import AutoSettings
from scanctl.feedback.auto.family import axis_models, scaled_model

__all__ = ["ErrorChannels"]


@dataclass
class ErrorChannels:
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
           pad_s: float) -> ErrorChannels:
        """The channels of ``table`` (a :class:`scanctl.planning.table.FeedforwardTable`) run in
        ``mode`` on the family's corners ``d = ±uncertainty``, ``g = ±gain_uncertainty``."""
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
            sisos = axis_models([scaled_model(model, d, gg)], Ts)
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
