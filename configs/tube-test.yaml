# Test model (paper §4): the nominal assembly with a heavier sample (eigenfrequencies
# about 1.5 % lower) and a 30 µm inner-bore offset in x and y (stronger x/y coupling).
tube:
  length: 0.050
  outer_diameter: 0.00635
  wall: 0.000635
  material: PZT-5H
  electrode_gap_deg: 5
  eccentricity: [30.0e-6, 30.0e-6]
holder:
  mass: 0.00068          # kg, holder body
  height: 0.003          # m
  sample_mass: 0.00056   # kg (nominal 0.0005)
  sample_height: 0.001   # m; the output point is the top of the sample, on the axis
mesh: {n_theta: 24, n_z: 20, n_r: 1}
modes: 12
damping: 0.005
