# Software-in-the-loop scanner: the planner designs on the nominal tube, the simulated plant
# is the test tube (heavier sample, 30 µm eccentricity, misaligned electrodes: it couples x and y
# like the paper's test model, §4).
scanner:
  name: tube0
  design_model: tube-nominal.yaml   # relative to this file
  plant_model: tube-test.yaml
amplifier:
  limit_v: 150.0          # V; output range ±limit_v (a typical HV piezo amplifier)
  slew_v_per_s: 2.0e6     # V/s (2 V/µs)
controller:
  # gains: auto (this scanner's): the controller of every job with feedback is designed for that
  # job from the design model alone, never the plant (scanctl/feedback/design.py): PI +
  # resonators at the harmonics of the job's fast axis (the internal model of a raster's periodic
  # errors, and of what a tube's x-y coupling carries between the axes) + damped shaping terms,
  # by a few linear programmes on the frequency responses of the design model's family. Cached in
  # $SCANCTL_CACHE/designs; `scanctl tune --job JOB` shows (and prints as fixed gains) a design.
  # gains: fixed (the default when the key is absent) runs kp, ki, damping, velocity | ppf, notch
  # and terms as written, e.g. the 50 kHz gains this scanner shipped before (designed for the paper
  # raster by `scanctl tune --job configs/jobs/paper-raster.yaml --method search --fresh`):
  #   {kp: 84242.7, ki: 2.02533e+10, damping: velocity,
  #    velocity: {gain: 1484.1, cutoff_hz: 3022.37, zeta: 0.0468044},
  #    notch: {freq_hz: 10156.3, zeta_zero: 0.016365, zeta_pole: 1.3049}}
  gains: auto
  auto:                    # what every design must guarantee on the design model's family
    ms_max: 2.5            # |S| <= 2.5 with every mode frequency ±2 % and the static gain ±0.5 %
    uncertainty: 0.02
    gain_uncertainty: 0.005
    stability_range: 0.05  # and stable with every mode frequency ±5 %
    harmonics: 8           # resonators at most
    k_max: 5.0             # |K| G0 above 1.5 f1 at most (the sensor noise the loop passes on)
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
  link: auto               # per tick: shm on this machine (auto), else zenoh; shm | zenoh force one
daemon:
  listen: tcp/127.0.0.1:7447   # where clients reach the daemon (scanctl submit --connect)
  # results_dir: absent: one folder per job + jobs.db (the job store) in the user's data folder,
  # ~/.local/share/scanctl/<scanner name> ($XDG_DATA_HOME, or $SCANCTL_DATA for the folder above
  # <scanner name>); a relative path is taken from this file's folder
  queue_size: 16               # jobs waiting beyond this are refused, not dropped
  state_hz: 20                 # decimated live telemetry on scanctl/<scanner>/state
  rrd: true                    # a Rerun recording with every job's results
