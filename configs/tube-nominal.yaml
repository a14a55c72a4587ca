# Design model: the nominal tube assembly of the paper (first bending resonance ~850 Hz).
# PZT-5H tube 50 mm long, 6.35 mm outer diameter, 0.635 mm wall, clamped at the base,
# with a rigid sample holder carrying a 0.5 g sample. A perfect tube: no bore offset, electrodes
# aligned with the sensor's x-y frame, equal drive of opposite electrodes (static x->y coupling
# -220 dB, numerical zero).
#
# Holder and sample are 6.1 mm in diameter (they sit on the 5.08..6.35 mm annulus of the top):
#   holder 0.68 g, 6.1 x 3 mm: 7.76 g/cm^3, a steel puck (AISI 430 magnetic stainless, 7.74);
#   sample 0.5 g, 6.1 x 1 mm:  17.1 g/cm^3, tungsten heavy alloy (90W-7Ni-3Fe, 16.9..17.2).
# (Until fe-2 they were 6.35 mm across, which made 7.2 and 15.8 g/cm^3; the same masses at 6.1 mm
# raise f1 by 0.004 %, 848.08 -> 848.11 Hz: only the bodies' own rotary inertia changes.)
tube:
  length: 0.050
  outer_diameter: 0.00635
  wall: 0.000635
  material: PZT-5H
  electrode_gap_deg: 5
  eccentricity: [0.0, 0.0]
holder:
  mass: 0.00068          # kg, holder body (steel)
  height: 0.003          # m
  diameter: 0.0061       # m, holder and sample
  sample_mass: 0.0005    # kg (tungsten heavy alloy)
  sample_height: 0.001   # m; the output point is the top of the sample, on the axis
mesh: {n_theta: 24, n_z: 20, n_r: 1}
modes: 12
damping: 0.005
