"""From a job and the design model to a feedforward table (paper §3).

:mod:`.smoothstep` (Gevrey steps, eq. 14, with exact derivatives) → :mod:`.flatness` (the flat
output of each axis, eq. 11–13) → :mod:`.raster` (the raster as superposed transitions) →
:mod:`.planner` (u_ff and w_ref, limits) → :mod:`.table` (the ``.npz`` table the loop plays).
"""

__all__: list[str] = []
