# Driver section for a National Instruments DAQ (nidaqmx; needs the NI-DAQmx runtime). Merge the
# `driver:` mapping into a daemon config. Bring-up on a rig: docs/ni-bringup.md.
driver:
  name: ni
  options:
    device: Dev1                         # as named in NI MAX
    ai:                                  # strain-gauge conditioner outputs, one per axis (x, y, z)
      channels: [Dev1/ai0, Dev1/ai1, Dev1/ai2]
      terminal_config: differential      # default | rse | nrse | differential | pseudo_differential
      min_v: -10.0
      max_v: 10.0
      um_per_v: 20.0                     # conditioner sensitivity: µm = (V - offset_v) * um_per_v
      offset_v: 5.0                      # the conditioner's output at the operating point
    ao:                                  # amplifier inputs, one per axis
      channels: [Dev1/ao0, Dev1/ao1, Dev1/ao2]
      min_v: 0.0                         # must contain the loop's axis limits
      max_v: 10.0
    sample_clock_source: ""              # "" = onboard clock; AO always runs on /Dev1/ai/SampleClock
    read_timeout_s: 0.5
    max_consecutive_late: 5              # late ticks (-209800/-209801/-209802/-201027) in a row → fault
    watchdog: {enabled: auto, timeout_s: 0.1}   # WatchdogTask: outputs safe if the process dies
