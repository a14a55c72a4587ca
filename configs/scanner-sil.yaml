# Software-in-the-loop scanner: the planner designs on the nominal tube, the simulated plant
# is the test tube (heavier sample, 30 µm eccentricity; paper §4).
scanner:
  name: tube0-sil
  design_model: tube-nominal.yaml   # relative to this file
  plant_model: tube-test.yaml
amplifier:
  limit_v: 150.0          # V; output range ±limit_v (a typical HV piezo amplifier)
  slew_v_per_s: 2.0e6     # V/s (2 V/µs)
controller: {}  # runtime settings: added by the runtime issue
sensor: {}      # runtime settings: added by the runtime issue
dac: {}         # runtime settings: added by the runtime issue
backend: {}     # runtime settings: added by the runtime issue
daemon: {}      # runtime settings: added by the runtime issue
