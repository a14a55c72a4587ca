"""Learning the tube the driver drives: excite it, estimate its frequency response, fit a modal model.

:mod:`.excitation` (periodic multisines within the scanner's limits) → :mod:`.experiment` (played
through the driver by the same control loop every job uses) → :mod:`.frf` (the 2×2 FRF and its
coherence from the steady-state periods) → :mod:`.fit` (a modal model, discrete and exact under
ZOH, fitted by variable projection) → a ``ModalModel`` file usable as ``scanner.design_model``.
"""

__all__: list[str] = []
