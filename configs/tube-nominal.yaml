# Design model: the nominal tube assembly of the paper (first bending resonance ~850 Hz).
# PZT-5H tube 50 mm long, 6.35 mm outer diameter, 0.635 mm wall, clamped at the base,
# with a rigid sample holder carrying a 0.5 g sample. A perfect tube: no bore offset, electrodes
# aligned with the sensor's x-y frame, equal drive of opposite electrodes (static x->y coupling
# -220 dB, numerical zero).
#
# Holder and sample are cylinders of the tube's outer diameter, 6.35 mm; their masses fit:
#   holder 0.68 g, 6.35 x 3 mm: 7.16 g/cm^3, grey cast iron (7.1..7.2) or zinc (7.13); not
#     aluminium (2.70: 0.26 g) nor steel (7.85: 0.75 g). A steel puck of the same mass would be
#     6.1 mm across (f1 +0.004 %, f3 +0.08 %).
#   sample 0.5 g, 6.35 x 1 mm: 15.8 g/cm^3, tungsten carbide (15.6..15.8).
tube:
  length: 0.050
  outer_diameter: 0.00635
  wall: 0.000635
  material: PZT-5H
  electrode_gap_deg: 5
  eccentricity: [0.0, 0.0]
holder:
  mass: 0.00068          # kg, holder body (cast iron)
  height: 0.003          # m
  sample_mass: 0.0005    # kg (tungsten carbide)
  sample_height: 0.001   # m; the output point is the top of the sample, on the axis
mesh: {n_theta: 24, n_z: 20, n_r: 1}
modes: 12
damping: 0.005
