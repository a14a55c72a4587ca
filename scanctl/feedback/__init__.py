"""The feedback of the 2DOF scheme (paper §4): control laws, the loop check, gain design.

:mod:`.laws` (PI + damping + notch + parallel terms, scalar and state-space), :mod:`.stability`
(the discrete closed loop on the design model; unstable gains are refused), :mod:`.design`
(``gains: auto``: the controller each job runs, designed for it by sequential LPs on the design
model's family, cached), :mod:`.tuning` (gains from |S| bands) and :mod:`.robust_tuning` (PI +
velocity + notch gains for one job by differential evolution).
"""

__all__: list[str] = []
