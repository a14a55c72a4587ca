"""A Rerun recording of an identification: the measured 2×2 FRF against the fitted model's."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from scanctl.identify.fit import ModalFit
from scanctl.identify.frf import Frf

__all__ = ["ENTRIES", "save_view"]

ENTRIES = {"x_to_x": (0, 0), "x_to_y": (1, 0), "y_to_y": (1, 1), "y_to_x": (0, 1)}


def save_view(path: str | Path, frf: Frf, fit: ModalFit, points: int = 600) -> Path:
    """Write ``path`` (.rrd): every FRF entry measured (on ``points`` log-spaced bins) and fitted.

    Parameters
    ----------
    path : the recording to write.
    frf : the measured FRF.
    fit : the fitted model.
    points : bins shown per curve.
    """
    import rerun as rr
    import rerun.blueprint as rrb

    from scanctl.runtime.telemetry import log_frf_curves

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream(application_id="scanctl-identify")
    rec.save(str(path), default_blueprint=rrb.Blueprint(
        rrb.Spatial2DView(origin="/frf", name="FRF measured (orange) and fitted (blue), dB re 1 m/V")))
    idx = np.unique(np.searchsorted(frf.f_hz, np.geomspace(frf.f_hz[0], frf.f_hz[-1], points))
                    .clip(0, frf.f_hz.size - 1))
    f = frf.f_hz[idx]
    # the model's frf is continuous-time; the measured one is sampled (ZOH + one sample of delay):
    # draw the fit as the identification saw it
    from scanctl.identify.fit import mode_basis

    phi = mode_basis(fit.model.omega_rad_s, fit.model.zeta, frf.Ts, f)
    m = fit.model
    H = np.einsum("fn,in,nj->fij", phi[:, :-1], m.c, m.b) + phi[:, -1, None, None] * m.d_static
    curves, colours = {}, {}
    for k, (name, (i, j)) in enumerate(ENTRIES.items()):
        curves[f"measured/{name}"] = (f, frf.H[idx, i, j])
        curves[f"fitted/{name}"] = (f, H[:, i, j])
        colours[f"measured/{name}"] = [230, 90 + 40 * k, 40]
        colours[f"fitted/{name}"] = [70, 140 + 25 * k, 230]
    log_frf_curves(rec, curves, colours)
    rec.flush()
    return path
