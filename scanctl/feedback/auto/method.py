"""The constants of the automatic gain design (``gains: auto``), in its cache key through
:data:`GAINS_VERSION`.

The first group is what every design guarantees besides ``controller.auto`` (``ms_max`` on the
frequency family, stability over the stability range); the second is numerics (speed, not what is
guaranteed: every iterate is checked on the fine grid and on the eigenvalues).
"""

from __future__ import annotations

__all__ = ["GAINS_VERSION", "STAB_BOUND", "PS_MAX", "SIGMA_MIN_HZ", "SIGMA_FLOOR_HZ", "BASE_FLOOR_HZ",
           "KI_START_G0", "KI_MIN_G0", "KI_CORNER", "W_TAU", "BASE_ITERS", "JOB_ITERS", "PRUNE_BELOW",
           "CUT_ROUNDS", "MAX_ACTIVE", "ROW_FACTOR", "PAD_S", "LP_MAX_ITER"]

GAINS_VERSION = "auto-2"  # bump when the method changes what a key designs

STAB_BOUND = 0.2  # |1 + L| >= 0.2 on the stability family (|S| <= 5 there), on the fine grid
PS_MAX = 1.2  # |G S| <= PS_MAX G0 on both families: the first mode damped to zeta ~ 1 / (2 PS_MAX)
SIGMA_MIN_HZ = 1.0  # every resonator converges at least this fast on the design model (rate / 2 pi)
SIGMA_FLOOR_HZ = 0.5  # no closed-loop pole of the stability family decays slower (0.32 s)
BASE_FLOOR_HZ = 2.0  # nor, in the per-rate base, slower than this (half the first mode's own 4.2 Hz)
KI_START_G0 = 20.0  # the base's first integrator (rad/s), inside the PI-alone limit of ~57 rad/s
KI_MIN_G0 = 50.0  # ki G0 at least (rad/s) once the integrator has joined
KI_CORNER = 0.1  # ki / kp >= 2 pi KI_CORNER f1: the integrator acts a decade below the first mode
W_TAU = 10.0  # cost of falling short of the damping bound (a cost of 1: all the error left)

BASE_ITERS, JOB_ITERS = 2, 5  # sequential LPs of the per-rate base and of the job's design
PRUNE_BELOW = 0.5  # a resonator whose decay rate x the scan's duration is below this is left out
CUT_ROUNDS = 3  # LP re-solves with cutting planes per iteration; then the step is halved
MAX_ACTIVE = 60  # frequencies in the cost: the largest weights (99.8 % of it at most), + 15 per group
ROW_FACTOR = 3.0  # a |1 + L| row enters the LP where |1 + L| is within this factor of its bound
PAD_S = 1.3  # zero padding past a job: 4 decay times of the slowest pole allowed (0.5 Hz)
# simplex iterations an LP may take (measured on the shipped scanners and jobs: 240-380): a bound
# that does not depend on the machine, where a wall-clock limit made the design depend on its load
# (on a loaded machine the same job was designed with 0 to 8 resonators)
LP_MAX_ITER = 20000
