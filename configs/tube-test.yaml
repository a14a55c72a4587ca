# Test model (paper §4): the nominal assembly with a heavier sample (eigenfrequencies about
# 1.5 % lower) and the imperfections of a real tube, which couple x and y like the paper's test
# model (Fig. 4: about -30 dB static x->y coupling, +10 dB over its -40 dB nominal).
#
# Static x->y coupling |G_yx| / |G_xx| of the full FE static gain, each imperfection alone on
# this assembly (fe-2, this mesh), and together:
#   bore offset 30 um in x and y only               -58.8 dB  (second order, ~ ex ey / (2 h^2))
#   electrode pattern rotated 1.5 deg only          -31.6 dB  (tan 1.5 deg: the bend turns with it)
#   x- quadrant mislaid by 0.5 deg only             -51.3 dB  (its gaps change: ~60 % of a half turn)
#   drive imbalance 2 % only                        -219 dB   (common mode: axial, no bend)
#   drive imbalance 2 % with the bore offset        -55.9 dB  (the thinner wall bends: adds -66.8 dB
#                                                              in amplitude, first order in d * e)
#   all together                                    -30.3 dB  (the amplitudes add)
# The y->x coupling is -31.6 dB (the rotation turns y the other way; the x- quadrant does not act
# on y).
#
# Holder as in tube-nominal.yaml (0.68 g of cast iron, 6.35 x 3 mm); the test sample, 0.56 g in
# 6.35 x 1 mm, is 17.7 g/cm^3: a tungsten heavy alloy (92.5-95 % W, 17.5..18.0).
tube:
  length: 0.050
  outer_diameter: 0.00635
  wall: 0.000635
  material: PZT-5H
  electrode_gap_deg: 5
  eccentricity: [30.0e-6, 30.0e-6]         # m, inner bore offset (lab/sensor frame)
  electrode_rotation_deg: 1.5              # all four quadrants against the sensor's x-y frame
  quadrant_offsets_deg: [0.0, 0.0, 0.5, 0.0]   # [x+, y+, x-, y-]: the x- electrode mislaid
  drive_imbalance: [0.02, 0.02]            # x+ gets (1 + 0.02) u_x, x- gets -(1 - 0.02) u_x
holder:
  mass: 0.00068          # kg, holder body (cast iron)
  height: 0.003          # m
  sample_mass: 0.00056   # kg (nominal 0.0005; tungsten heavy alloy)
  sample_height: 0.001   # m; the output point is the top of the sample, on the axis
mesh: {n_theta: 24, n_z: 20, n_r: 1}
modes: 12
damping: 0.005
