"""The feedback of the 2DOF scheme (paper §4): control laws, the loop check, gain design.

- :mod:`.laws`: PI + damping + notch + parallel terms, scalar and state-space;
- :mod:`.stability`: the discrete closed loop on the design model (unstable gains are refused);
- :mod:`.auto`: ``gains: auto``, the one gain design every run uses: the controller each job
  runs, designed for it by sequential LPs on the design model's family, cached
  (:mod:`.design` keeps its former names);
- :mod:`.uncertainty`: the uncertainty set a design model is known to;
- :mod:`.envelope`: the feedback command a design predicts for a job (what the supervisor bounds);
- :mod:`.tuning`: generic gains from |S| bands, for ``scanctl tune`` without a job, and the
  frequency responses the designs share;
- :mod:`.robust_tuning`: opt-in (``scanctl tune --job JOB --method search``): PI + velocity +
  notch gains for one job by differential evolution.
"""

__all__: list[str] = []
