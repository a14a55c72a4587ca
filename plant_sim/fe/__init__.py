"""Finite-element model of the tube assembly (paper §2, eq. 1–10) and beam-theory references.

config (:mod:`.tube_config`) → mesh (:mod:`.mesh`) → material tensors (:mod:`.material`) →
assembly (:mod:`.assembly`) + rigid holder (:mod:`.holder`) → condensation, eigen-solve and
modal truncation (:mod:`.fem`); :mod:`.beam` holds the closed-form references the FE is checked
against.
"""


__all__: list[str] = []
