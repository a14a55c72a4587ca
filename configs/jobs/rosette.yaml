# A user's own path (scan.path): a three-petal rosette, 4 µm petals, 40 turns a second (the petal
# tips pass at 120 Hz), 20 kHz samples t, x, y (s, m) in rosette-path.csv. The planner checks it
# against the amplifier (a refusal names the file's sample and the limit), enters it from rest and
# leaves it to rest, and inverts the design model over it.
scan:
  range: [8.0e-6, 8.0e-6]     # m, the image frame
  path: rosette-path.csv      # relative to this file; .npz with t, x, y works too
control:
  mode: 2dof
  rate_hz: 50000
