# Driver section for a National Instruments DAQ (nidaqmx; needs the NI-DAQmx runtime). Merge the
# `driver:` mapping into a daemon config. Bring-up on a rig, wiring and recovery: docs/ni-bringup.md.
# Devices: a PCIe/PXIe X Series or a cDAQ controller (USB devices have no hardware-timed single point).
driver:
  name: ni
  options:
    device: Dev1                         # as nilsdev / NI MAX name it (a cDAQ chassis: cDAQ1)
    ai:                                  # strain-gauge conditioner outputs, one per axis (x, y, z)
      channels: [Dev1/ai0, Dev1/ai1, Dev1/ai2]
      terminal_config: differential      # default | rse | nrse | differential | pseudo_differential
      min_v: -10.0
      max_v: 10.0
      um_per_v: 20.0                     # conditioner sensitivity: µm = (V - offset_v) * um_per_v
      offset_v: 5.0                      # the conditioner's output at the operating point
    ao:                                  # amplifier inputs, one per axis
      channels: [Dev1/ao0, Dev1/ao1, Dev1/ao2]
      min_v: 0.0                         # must contain the loop's axis limits and the safe value
      max_v: 10.0
    enable:                              # the amplifier's enable input (active high: fail-safe, see docs)
      line: Dev1/port0/line0             # driven high only while the loop runs; watchdog expiry -> low
    pacing: wait                         # wait: DAQmx Wait For Next Sample Clock (late ticks seen) | read
    sample_clock_source: ""              # "" = onboard clock; AO always runs on /Dev1/ai/SampleClock
    read_timeout_s: 0.05                 # < watchdog.timeout_s: a stalled clock is reported as a timeout
    max_consecutive_late: 5              # late ticks (-209800..-209803, -201027) in a row -> fault
    max_consecutive_errors: 3            # wait/read timeouts in a row -> fault
    watchdog:
      enabled: auto                      # auto: run without only if the device has none (-200662), loudly
      timeout_s: 0.1                     # <= 34 s on X Series, <= 107 s on cDAQ
      ao_expiration: auto                # AO to the safe volts on expiry where supported (cDAQ; not X Series)
