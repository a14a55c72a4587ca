"""The feedback of the 2DOF scheme (paper §4): control laws, the loop check, gain design.

:mod:`.laws` (PI + damping + notch, scalar and state-space), :mod:`.stability` (the discrete
closed loop on the design model; unstable gains are refused), :mod:`.tuning` (gains from |S|
bands) and :mod:`.robust_tuning` (gains for one job on a family of design models).
"""

__all__: list[str] = []
