# A Lissajous scan chosen by its frame time and resolution: a 0.1 s frame resolving 48 pixels a
# side gives x and y tones of 380 and 370 Hz (n = ceil(π·48/4) = 38 times the 10 Hz frame rate).
# Give fx_hz and fy_hz instead to choose the tones yourself; phase_deg shifts x against y.
scan:
  range: [10.0e-6, 10.0e-6]   # m, the frame the two sines span
  pattern: lissajous
lissajous:
  frame_s: 0.1
  resolution: 48
  phase_deg: 90
control:
  mode: 2dof
  rate_hz: 50000
