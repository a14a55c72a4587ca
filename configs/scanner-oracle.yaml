# An oracle scanner: the planner designs on the test tube itself, the plant the SIL simulates.
# No real instrument knows its tube this well; it shows what the feedforward can do with a perfect
# model (a bound for what identification can reach): with planner.coupling true the paper raster
# tracks to the 0.2 nm sensor noise, the SISO plan of the paper leaves the coupling (~100 nm).
# The feedback gains are the SIL scanner's.
scanner:
  name: tube0
  design_model: tube-test.yaml     # the plant itself: an oracle (relative to this file)
  plant_model: tube-test.yaml
amplifier:
  limit_v: 150.0          # V; output range ±limit_v (a typical HV piezo amplifier)
  slew_v_per_s: 2.0e6     # V/s (2 V/µs)
controller:
  # PI on the tracking error plus band-limited velocity feedback that damps the first bending
  # mode, through a wide notch that keeps the loop stable at the 14 and 25 kHz modes
  # (scanctl/feedback/laws.py). Designed on the design model alone, for the paper raster, robust to
  # ±2 % on every mode frequency and ±0.5 % on the static gain, stable over ±5 %, by
  #   scanctl tune --scanner configs/scanner-sil.yaml --job configs/jobs/paper-raster.yaml --fresh
  # (|S| <= 2.46; kp*G0 = 0.016, ki*G0 = 3914 rad/s; predicted to leave <= 31 % (x) and
  # 39 % (y) of the feedforward's error on that family).
  kp: 84242.7              # V/m
  ki: 2.02533e+10          # V/(m s)
  damping: velocity        # velocity | ppf | none
  velocity:
    gain: 1484.1           # V s/m on the filtered error rate
    cutoff_hz: 3022.37     # 2nd-order roll-off of the differentiator
    zeta: 0.0468044
  notch:                   # band-stop on the damping path; freq_hz: 0 for none
    freq_hz: 10156.3
    zeta_zero: 0.016365
    zeta_pole: 1.3049
  ppf:                     # used with damping: ppf (positive position feedback)
    gain: 2.67e5           # V/m (gain * G0 = 0.05)
    freq_hz: 882.8
    zeta: 0.396
  antiwindup: true
sensor:                    # capacitive displacement sensor + ADC
  noise_m: 0.2e-9          # RMS per sample
  adc_bits: 20
  adc_range_m: 50.0e-6     # ADC full scale ±50 µm: LSB 95 pm
  seed: 1
dac:
  bits: 20                 # over ±limit_v: LSB 0.29 mV
  amp_gain: 1.0            # tube volts per commanded volt
loop:
  clock: lockstep          # lockstep (virtual time) | realtime (wall clock)
  ramp_s: 2.0e-3           # every stop ramps the outputs to zero over this time
  overrun_policy: fault    # fault (and ramp) | continue, past these many late ticks:
  max_overruns: 100        #   in all
  max_consecutive_overruns: 3   # in a row (the loop check assumes every period is kept)
  spin_s: 200.0e-6         # realtime: sleep until this long before a deadline, then spin
backend:
  kind: zenoh              # zenoh: the plant as its own process (SIL) | sim: in-process
  endpoint: null           # null: scanctl run starts plant-sim serve on a free loopback port
  zenoh_config: null       # Zenoh json5 (TLS, user/password, ACL), relative to this file
  name: tube0              # plant name: keys scanctl/plant/<name>/...
  reply_timeout_s: 0.5     # lockstep: no measurement this long after a command -> fault
  connect_timeout_s: 10.0  # wait this long for the plant's liveliness token
  lease_ms: 1000           # Zenoh lease: a frozen peer is dropped after about this long
daemon:
  listen: tcp/127.0.0.1:7447   # where clients reach the daemon (scanctl submit --connect)
  # results_dir: absent: one folder per job + jobs.db (the job store) in the user's data folder,
  # ~/.local/share/scanctl/<scanner name> ($XDG_DATA_HOME, or $SCANCTL_DATA for the folder above
  # <scanner name>); a relative path is taken from this file's folder
  queue_size: 16               # jobs waiting beyond this are refused, not dropped
  state_hz: 20                 # decimated live telemetry on scanctl/<scanner>/state
  rrd: true                    # a Rerun recording with every job's results
