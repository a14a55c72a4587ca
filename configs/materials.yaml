# Piezoceramic materials in stress-charge form (c^E, e, eps^S), Voigt order
# (11, 22, 33, 23, 13, 12), poling along local axis 3.
# Source: Erturk & Inman (2011), Piezoelectric Energy Harvesting, App. E,
# strain-charge data converted to stress-charge.
# Exponents are written with a sign and a mantissa dot (1.272e+11), so that every YAML 1.1
# loader (yaml.safe_load too) reads them as floats, not strings.
PZT-5H:
  density: 7500.0            # kg/m^3
  c11: 1.272e+11             # Pa
  c12: 8.02e+10
  c13: 8.47e+10
  c33: 1.174e+11
  c44: 2.30e+10
  c66: 2.35e+10
  e31: -6.62                 # C/m^2
  e33: 23.24
  e15: 17.03
  eps11_rel: 1704.0          # eps^S / eps0
  eps33_rel: 1434.0
PZT-5A:
  density: 7750.0
  c11: 1.203e+11
  c12: 7.52e+10
  c13: 7.51e+10
  c33: 1.109e+11
  c44: 2.11e+10
  c66: 2.26e+10
  e31: -5.35
  e33: 15.78
  e15: 12.29
  eps11_rel: 919.0
  eps33_rel: 827.0
