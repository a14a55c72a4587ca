# Nominal scanner: design model and simulated plant are the same nominal tube (paper §4.2).
scanner:
  name: tube0-nominal
  design_model: tube-nominal.yaml   # relative to this file
  plant_model: tube-nominal.yaml
amplifier:
  limit_v: 150.0          # V; output range ±limit_v (a typical HV piezo amplifier)
  slew_v_per_s: 2.0e6     # V/s (2 V/µs)
controller: {}  # runtime settings: added by the runtime issue
sensor: {}      # runtime settings: added by the runtime issue
dac: {}         # runtime settings: added by the runtime issue
backend: {}     # runtime settings: added by the runtime issue
daemon: {}      # runtime settings: added by the runtime issue
