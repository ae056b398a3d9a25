# pzctl daemon configuration: the simulated XYZ200M stage (the default; no hardware needed).
# Check it with:  pzctl config check config/pzctl-sim.yaml
# Relative paths are relative to this file's directory.

name: pzctl                 # instance name: the control socket is <runtime dir>/<name>.sock
runtime_dir: null           # null: $PZCTL_RUNTIME_DIR, $RUNTIME_DIRECTORY (systemd), /run/pzctl (root),
                            #       $XDG_RUNTIME_DIR/pzctl

loop:
  rate_hz: 5000             # tick rate [Hz]
  pacing: auto              # auto (hardware if the driver has a sample clock) | software | hardware
  spin_us: null             # software pacing: sleep until deadline - spin_us, then spin
                            #   (null: 60 µs under SCHED_FIFO, 150 µs otherwise)
  cpu: 1                    # pin the loop process to this CPU (null: no pinning); the solver avoids it
  sched_fifo: false         # SCHED_FIFO for the tick: on a lab PC with an isolated CPU (see docs/daemon.md);
  priority: 50              #   off here: a FIFO spinner on a shared 2-vCPU VM starves kernel threads
  nice: -10                 # the loop process's nice value (matters when FIFO is off or refused)
  max_missed_ms: 50           # a stall this long (missed ticks in a row) is a fault; a shorter one holds
  fault_action: hold          # on a fault: hold the last output, or ramp (to safe_v at the slew limit)
  rate_check: refuse          # at start: refuse a rate this machine cannot sustain (or warn, or off)
  max_driver_errors: 10        # fault after this many consecutive driver errors
  transition_s: 0.05           # mode switches blend over this time (bumpless)

# Per axis: amplifier input range and slew limit (never exceeded), safe value (where outputs ramp on a
# fault or stop), linear gain and centre (initial model, trajectories), valid sensor range (a reading
# outside it, or NaN, is a fault). Positions are µm relative to the operating point (u_center).
axes:
  - {name: x, v_min: 0.0, v_max: 10.0, u_center: 5.0, gain_um_per_v: 18.78, slew_v_per_s: 2000.0,
     safe_v: 0.0, stroke_um: [-150.0, 150.0]}
  - {name: y, v_min: 0.0, v_max: 10.0, u_center: 5.0, gain_um_per_v: 18.78, slew_v_per_s: 2000.0,
     safe_v: 0.0, stroke_um: [-150.0, 150.0]}
  - {name: z, v_min: 0.0, v_max: 10.0, u_center: 5.0, gain_um_per_v: 18.78, slew_v_per_s: 2000.0,
     safe_v: 0.0, stroke_um: [-150.0, 150.0]}

control:
  mode: comp                # open | comp | comp+dec (comp+dec needs decoupler:)
  decoupler: null           # a decoupling-controller YAML (pzctl.control)

model:
  initial: linear           # 'linear' (from gain/u_center) or a parameter-set YAML (pzctl weights save)
  n_plays: 10

ident:
  enabled: true             # online re-identification in the solver process
  n_k: 500                  # samples per database
  n_t: 10                   # databases in the recursive window
  feed_period_s: 0.01       # how often samples are handed to the solver

reference:
  approach_speed_um_s: 200  # a new trajectory or move starts from the current reference at this speed

driver:
  name: sim                 # entry point in group pzctl.drivers (or module:Class)
  options:
    stage_config: xyz200m-sim.yaml
    seed: 0

recorder:
  chunk_s: 0.25             # rows reach the file in chunks this long (a killed daemon loses < 1 chunk)

supervisor:
  watchdog_timeout_s: 2.0   # the loop faults if the supervisor's heartbeat stops this long

log:
  level: info
  format: auto              # auto: JSON under systemd or when not a terminal, readable on a terminal

server:
  max_request_bytes: 65536
  socket_mode: "0660"
  group: null               # group owning the socket (e.g. pzctl)
