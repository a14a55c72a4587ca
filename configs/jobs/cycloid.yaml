# A cycloid: a 5 µm circle at 250 Hz whose centre drifts along x across the 10 µm frame, 0.2 µm
# a revolution (50 turns, 0.2 s).
scan:
  range: [10.0e-6, 10.0e-6]   # m, the image frame
  pattern: cycloid
cycloid:
  frequency_hz: 250
  pitch_m: 0.2e-6             # or revolutions: 50
  radius_m: 5.0e-6            # default: half of scan.range[1]
control:
  mode: 2dof
  rate_hz: 50000
