# Driver section for an industrial controller over Modbus TCP (or RTU). Merge the `driver:` mapping into a
# daemon config. Try it without hardware:  pzctl sim serve --modbus 127.0.0.1:5020
driver:
  name: modbus
  options:
    transport: tcp             # tcp | rtu
    host: 127.0.0.1
    port: 5020
    # rtu: serial_port: /dev/ttyUSB0, baudrate: 115200, parity: N, stopbits: 1, bytesize: 8
    device_id: 1
    timeout_s: 0.05
    max_consecutive_errors: 10
    batch: auto                # one FC 23 per tick when positions are holding registers (not here)
    reconnect: {attempts: 5, interval_s: 0.5}
    registers:                 # or  register_map: my-controller-map.yaml
      word_order: big          # 32-bit values: high word first
      setpoint:                # amplifier input volts, holding registers 0..5 (x, y, z)
        table: holding
        address: 0
        type: float32
        scale: 1.0             # register = volts * scale + offset
        offset: 0.0
      position:                # measured µm, input registers 0..5 (x, y, z)
        table: input
        address: 0
        type: float32
        scale: 1.0             # µm = register * scale + offset
        offset: 0.0
