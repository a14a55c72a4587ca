"""The commissioning report: ``report.md`` and the measured-vs-fitted FRF with its noise band."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["frf_figure", "write_report"]

ENTRIES = (("x→x", 0, 0), ("x→y", 1, 0), ("y→x", 0, 1), ("y→y", 1, 1))


def frf_figure(ident: Any, path: Path) -> Path:
    """|H| of each entry, measured and fitted (as the identification saw it: sampled, ZOH), with
    the measured noise ``σ_H`` as a band; the residual ``|H - Ĥ|`` under it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from scanctl.identify.fit import mode_basis

    frf, m = ident.frf, ident.fit.model
    phi = mode_basis(m.omega_rad_s, m.zeta, frf.Ts, frf.f_hz)
    Hm = np.einsum("fn,in,nj->fij", phi[:, :-1], m.c, m.b) + phi[:, -1, None, None] * m.d_static
    fig, axes = plt.subplots(2, 2, figsize=(11, 7), sharex=True)
    for ax, (name, i, j) in zip(axes.ravel(), ENTRIES, strict=True):
        f = frf.f_hz
        ax.loglog(f, np.abs(frf.H[:, i, j]), color="tab:orange", lw=0.6, label="measured")
        ax.loglog(f, np.abs(Hm[:, i, j]), color="tab:blue", lw=0.8, ls="--", label="fitted")
        ax.loglog(f, np.abs(frf.H[:, i, j] - Hm[:, i, j]), color="0.5", lw=0.4, label="|measured - fitted|")
        if frf.sigma is not None:
            ax.fill_between(f, 1e-30, frf.sigma[:, i, j], color="tab:red", alpha=0.25, label="noise σ_H")
        lo = np.percentile(np.abs(frf.H[:, i, j]), 1) / 1e3
        ax.set_ylim(max(lo, 1e-16), 3 * np.abs(frf.H[:, i, j]).max())
        ax.set_title(f"u_{name[0]} → w_{name[-1]}")
        ax.grid(True, which="both", alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("frequency (Hz)")
    for ax in axes[:, 0]:
        ax.set_ylabel("|H| (m/V)")
    axes[0, 0].legend(fontsize=8, loc="lower left")
    fig.suptitle(f"identified: {m.n_modes} modes, misfit {ident.fit.misfit:.2f} × the measured noise")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _mode_table(ident: Any) -> list[str]:
    m, fit = ident.fit.model, ident.fit
    rows = ["| mode | f (Hz) | ±95 % | ζ | ±95 % | axis |", "|---|---|---|---|---|---|"]
    for k in range(m.n_modes):
        rows.append(f"| {k + 1} | {m.f_hz[k]:.3f} | {100 * fit.f_ci_rel[k]:.2g} % | {m.zeta[k]:.5f} | "
                    f"{100 * fit.zeta_ci_rel[k]:.2g} % | {m.axis[k]} |")
    return rows


def write_report(res: Any, scanner: Any) -> dict[str, str]:
    """``report.md`` (and ``frf.png``) in ``res.out``; returns their paths."""
    out: dict[str, str] = {}
    lines = [f"# Commissioning {scanner.name}", "",
             f"**{'commissioned' if res.ok else 'NOT commissioned'}**"
             + ("" if res.ok else f": {res.reason}"),
             "", f"{res.plant_time_s:.2f} s of plant time, {res.wall_s:.1f} s wall.", ""]
    if res.ident is not None:
        ident, v = res.ident, res.ident.verdict
        g = ident.fit.model.static_gain()
        out["figure"] = str(frf_figure(ident, res.out / "frf.png"))
        lines += ["## The fit", "",
                  f"- misfit {v.misfit:.3f} × the measured noise σ_H (1: at it), FRF signal-to-noise "
                  f"{v.snr:.3g}",
                  f"- static gain x {g[0, 0] * 1e6:.5f} µm/V ±{100 * v.gain_ci_rel[0]:.2g} %, "
                  f"y {g[1, 1] * 1e6:.5f} µm/V ±{100 * v.gain_ci_rel[1]:.2g} %",
                  f"- coupling x→y {20 * np.log10(abs(g[1, 0] / g[0, 0])):.2f} dB (sign "
                  f"{'+' if g[1, 0] * g[0, 0] > 0 else '-'}), "
                  f"y→x {20 * np.log10(abs(g[0, 1] / g[1, 1])):.2f} dB",
                  f"- uncertainty set: {ident.fit.model.meta.get('uncertainty')}",
                  f"- verdict: {'accepted' if v.ok else 'refused: ' + '; '.join(v.reasons)}",
                  f"- excitation {ident.experiment.amplitude_v:.4g} V per bin (at most "
                  f"{ident.experiment.max_amplitude_v:.4g} V), {ident.experiment.periods} periods", "",
                  *_mode_table(ident), "", "![measured and fitted FRF](frf.png)", ""]
    if res.hysteresis is not None:
        h = res.hysteresis
        lines += ["## Hysteresis and creep", "", f"- loop width x {100 * h.width[0]:.2f} %, "
                  f"y {100 * h.width[1]:.2f} % of the range; fit error {h.fit_error}", ""]
    if res.loops:
        lines += ["## Loops (auto gains on the identified model)", "",
                  "| job | mode | max |S| | predicted error left (x, y) | worst radius on the set | stable |",
                  "|---|---|---|---|---|---|"]
        for lp in res.loops:
            fam = lp.predicted.get("family", {})
            lines.append(f"| {Path(lp.job).name} | {lp.mode} | {lp.s_max:.2f} | "
                         f"{100 * fam.get('x', np.nan):.0f} %, {100 * fam.get('y', np.nan):.0f} % | "
                         f"{lp.worst_radius:.6f} | {'yes' if lp.stable else 'NO'} |")
    (res.out / "report.md").write_text("\n".join(lines) + "\n")
    out["report"] = str(res.out / "report.md")
    return out
