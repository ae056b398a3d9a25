# Driver section for a microcontroller ADC/DAC front-end on USB serial (pzctl binary streaming protocol,
# docs/serial-protocol.md). Merge the `driver:` mapping into a daemon config.
# Try it without hardware:  pzctl sim serve --serial   (prints the pty path to put in `port:`)
driver:
  name: serial
  options:
    port: /dev/serial/by-id/usb-pzctl_frontend-if00   # a stable path; /dev/ttyACM0 also works
    baudrate: 2000000          # ignored by USB CDC-ACM devices and ptys
    clock: host                # host: the daemon's pacer sets the rate, one SAMPLE per SETPOINT
                               # device: the front-end's sample clock paces the loop (hardware pacing)
    timeout_s: 0.02            # a tick without a SAMPLE after this long is a counted error
    max_consecutive_errors: 10 # errors in a row before the driver faults
    watchdog_ms: 100           # the front-end outputs the safe value after this long without a setpoint
    handshake_timeout_s: 1.0
    reconnect:
      attempts: 0              # > 0: reopen the port this many times after the device disappears
      interval_s: 0.5

# The text-protocol alternative (slower loops), for controllers that speak e.g. SVA/POS?:
# driver:
#   name: serial-ascii
#   options:
#     port: /dev/ttyUSB0
#     baudrate: 115200
#     axis_ids: ["1", "2", "3"]
#     timeout_s: 0.1
#     commands: {write: "SVA {axis} {volts:.6f}", read: "POS? {axis}", identify: "*IDN?",
#                error_query: "ERR?", stop: "STP"}
