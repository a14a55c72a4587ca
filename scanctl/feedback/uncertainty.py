"""What a design model is known to: the uncertainty set an auto design must hold on.

An identified model carries its set in ``meta["uncertainty"] = {"frequency": f_rel, "gain": g_rel,
"source": "identified"}`` (relative half-widths, from the fit's confidence intervals; written by
identification). A model without one is a finite-element model nobody measured, and gets
``FE_FREQUENCY`` and ``FE_GAIN``:

- **±12 % in every mode frequency.** ``f ∝ sqrt(stiffness / mass)``: the elastic modulus of a
  PZT-5H batch spreads by about ±10 % (manufacturers' tolerance on ``s_11^E``; a frequency spread
  of ±5 %), the tube's wall and length by a few per cent of machining (±2–3 % in frequency), and
  the mount — epoxy, a clamp — is softer than the FE model's rigid base, which lowers the first
  bending mode by several per cent more (a compliant root; −5 % and beyond for a soft glue line).
  Summed, about ±12 %: the tubes this runtime was tried on were 5–15 % away from their FE model.
- **±15 % in the static gain.** ``G0 ∝ d31 L² / (D t)``: the ``d31`` of a batch spreads by
  ±10–20 % (its tolerance is the widest of the datasheet's), and the geometry by a few per cent.

Explicit ``controller.auto`` settings (``uncertainty``, ``gain_uncertainty``) still win: a user who
states the set is believed. :func:`resolve_auto` fills in what was left to the model, and widens
``stability_range`` to cover the set (a loop must at least be stable where its |S| bound holds).
"""

from __future__ import annotations

from dataclasses import replace

from plant_sim.modal import ModalModel
from scanctl.config.controller import AutoSettings

__all__ = ["FE_FREQUENCY", "FE_GAIN", "model_uncertainty", "resolve_auto"]

FE_FREQUENCY = 0.12  # see the module docstring
FE_GAIN = 0.15


def model_uncertainty(model: ModalModel) -> tuple[float, float, str]:
    """``(freq_rel, gain_rel, source)`` of a design model: its ``meta["uncertainty"]``, else the
    FE model's (``FE_FREQUENCY``, ``FE_GAIN``, ``"fe"``).

    Parameters
    ----------
    model : the design model (or the loop's view of it: ``with_input_gain`` keeps the meta).
    """
    u = (model.meta or {}).get("uncertainty")
    if isinstance(u, dict) and "frequency" in u and "gain" in u:
        return float(u["frequency"]), float(u["gain"]), str(u.get("source", "identified"))
    return FE_FREQUENCY, FE_GAIN, "fe"


def resolve_auto(auto: AutoSettings, model: ModalModel) -> AutoSettings:
    """``auto`` with the uncertainties it left open (``None``) taken from the model
    (:func:`model_uncertainty`), the stability range at least the frequency set."""
    if auto.uncertainty is not None and auto.gain_uncertainty is not None:
        return auto
    f, g, _ = model_uncertainty(model)
    f = min(f, 0.2) if auto.uncertainty is None else auto.uncertainty
    g = min(g, 0.2) if auto.gain_uncertainty is None else auto.gain_uncertainty
    return replace(auto, uncertainty=f, gain_uncertainty=g, stability_range=max(auto.stability_range, f))
