"""``gains: auto``: the controller a job runs, designed for that job from the design model alone.

Structure (:mod:`scanctl.feedback.laws`, :mod:`.basis`): PI plus parallel second-order terms,

``K(z) = kp + ki Ts z/(z - 1) + sum_m Ts [c_m z/(z - p_m) + conj(c_m) z/(z - conj(p_m))]``,

with the poles fixed before the design and the residues designed:

- **resonators** (undamped poles) at the harmonics ``k f_fast`` of the job's fast axis that carry
  the most of the error the loop must remove: the internal model of a raster's periodic errors
  (Francis & Wonham, Automatica 12:457, 1976). A raster's errors are periodic: the y triangle's
  (odd harmonics), the x staircase's (every line, even harmonics), and what the x–y coupling of
  a real tube carries from one axis into the other (the triangle in x): a SISO loop (paper §4,
  Fig. 3) rejects them where it has gain, and a resonator gives it infinite gain exactly there;
- **shaping terms**, damped poles at fixed multiples of the first mode and of the rate, which
  let the design damp the first bending mode and roll the loop off past it.

Method: a fixed-structure frequency-domain design by convex optimisation on frequency
responses of several models (Karimi & Galdos, "Fixed-order H-infinity controller design for
nonparametric models by convex optimization", Automatica 46:1388, 2010; Karimi, Nicoletti & Zhu,
"Robust H-infinity controller design using frequency-domain data via convex optimization",
Int. J. Robust Nonlinear Control 28:3766, 2018): sequential linear programmes over the residues
on the design model's family ``P_(d,g)`` (every mode frequency of eq. (10) ``× (1 + d)``, the
static gain ``× (1 + g)``). The modules, one job each:

- :mod:`.method`: the method's constants (in the cache key through ``GAINS_VERSION``);
- :mod:`.family`: the family and each member's axes under ZOH, eq. (11), in closed form;
- :mod:`.basis`: the controller's structure, linear in its parameters;
- :mod:`.channels`: the errors the loop must remove for one planned job;
- :mod:`.problem`: the grids, the family's responses on them, the harmonics chosen;
- :mod:`.lp`: one LP step (the rows and the cost) and the fine-grid check;
- :mod:`.iterate`: the sequential LPs and the stages (the per-rate base, the resonators joining,
  the slow ones left out);
- :mod:`.gains`: one job's design, checked on the eigenvalues (no cache);
- :mod:`.predict`: the worst error fractions a controller leaves on the family;
- :mod:`.cache`: the controller a job runs (:func:`job_controller`), from the design cache.

The design never sees the plant model.
"""

from scanctl.feedback.auto.basis import Basis, shaping_poles
from scanctl.feedback.auto.cache import RasterFeatures, features_of, gains_dir, gains_key, job_controller
from scanctl.feedback.auto.family import scaled_model
from scanctl.feedback.auto.gains import AutoGains, auto_gains
from scanctl.feedback.auto.method import GAINS_VERSION
from scanctl.feedback.auto.predict import predict

__all__ = ["GAINS_VERSION", "scaled_model", "RasterFeatures", "AutoGains", "gains_dir", "gains_key",
           "features_of", "shaping_poles", "Basis", "auto_gains", "predict", "job_controller"]
