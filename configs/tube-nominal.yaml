# Design model: the nominal tube assembly of the paper (first bending resonance ~850 Hz).
# PZT-5H tube 50 mm long, 6.35 mm outer diameter, 0.635 mm wall, clamped at the base,
# with a rigid sample holder (aluminium cylinder, 3 mm high) carrying a 0.5 g sample.
tube:
  length: 0.050
  outer_diameter: 0.00635
  wall: 0.000635
  material: PZT-5H
  electrode_gap_deg: 5
  eccentricity: [0.0, 0.0]
holder:
  mass: 0.00068          # kg, holder body
  height: 0.003          # m
  sample_mass: 0.0005    # kg
  sample_height: 0.001   # m; the output point is the top of the sample, on the axis
mesh: {n_theta: 24, n_z: 20, n_r: 1}
modes: 12
damping: 0.005
