# A constant-angular-velocity spiral from the centre out: 250 revolutions a second (0.3 of the
# nominal tube's first mode), 0.2 µm between turns (under the 48-pixel image's 0.21 µm pixel),
# 5 µm radius: 25 turns, a 0.1 s frame. It starts and ends at rest through the planner's Gevrey
# entry and exit; the feedforward is the design model's stable inversion over the whole path.
scan:
  range: [10.0e-6, 10.0e-6]   # m, the image frame (the spiral fills its inscribed disc)
  pattern: spiral
spiral:
  frequency_hz: 250
  pitch_m: 0.2e-6
  velocity: angular           # or linear: constant tip speed from inner_radius_m out
control:
  mode: 2dof
  rate_hz: 50000
