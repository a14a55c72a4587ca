"""The names the automatic gain design had when it was one module, kept for existing scripts.

The design lives in :mod:`scanctl.feedback.auto` (one module per job: the problem, the LP step,
the iterations, the prediction, the cache). Old name → new name:

- ``controller_for`` → :func:`scanctl.feedback.auto.job_controller`
- ``design_controller`` → :func:`scanctl.feedback.auto.auto_gains`
- ``AutoDesign`` → :class:`scanctl.feedback.auto.AutoGains`
- ``design_key`` → :func:`scanctl.feedback.auto.gains_key`
- ``design_dir`` → :func:`scanctl.feedback.auto.gains_dir`
- ``DESIGN_VERSION`` → :data:`scanctl.feedback.auto.GAINS_VERSION`
- ``scaled_model``, ``RasterFeatures``, ``features_of``, ``shaping_poles``, ``Basis``,
  ``predict``: the same names in :mod:`scanctl.feedback.auto`.
"""

from __future__ import annotations

from scanctl.feedback.auto import (
    GAINS_VERSION,
    AutoGains,
    Basis,
    RasterFeatures,
    auto_gains,
    features_of,
    gains_dir,
    gains_key,
    job_controller,
    predict,
    scaled_model,
    shaping_poles,
)

__all__ = ["DESIGN_VERSION", "scaled_model", "RasterFeatures", "AutoDesign", "design_dir", "design_key",
           "features_of", "shaping_poles", "Basis", "design_controller", "predict", "controller_for"]

DESIGN_VERSION = GAINS_VERSION
AutoDesign = AutoGains
design_dir = gains_dir
design_key = gains_key
design_controller = auto_gains
controller_for = job_controller
