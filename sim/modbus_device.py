"""An emulated Modbus TCP controller: a real pymodbus server on loopback whose registers the plant drives.

The server serves the same register map the driver uses (:mod:`pzctl.hw.modbus_map`): setpoint holding
registers in, position input (or holding) registers out. The plant advances one sample per tick, latched
on the first read of the position registers after a setpoint write (FC 16 then FC 04, or one FC 23), so
the emulated controller behaves like a sampled system clocked by its host.

It runs its own asyncio loop in a thread. Fault hooks for tests: :meth:`fail_next` (exception responses),
:meth:`delay_next` (answers later than the client's timeout), :meth:`go_away` / :meth:`come_back` (the
server stops listening and drops its connections, then returns on the same port), and a setpoint
watchdog (``watchdog_s``) that puts the outputs to the safe value when the host stops writing.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from pzctl.hw.modbus_map import RegisterMap, decode_raw, encode_raw

PlantStep = Callable[[np.ndarray], np.ndarray]


class ModbusDeviceEmulator:
    def __init__(self, plant_step: PlantStep, reg_map: RegisterMap, *, v_safe: Sequence[float],
                 host: str = "127.0.0.1", port: int = 0, device_id: int = 1, watchdog_s: float = 0.0,
                 serial_port: str | None = None, baudrate: int = 115200):
        self.plant_step = plant_step
        self.map = reg_map
        self.n = reg_map.n_axes
        self.v_safe = np.asarray(v_safe, float)
        self.host = host
        self.port = port
        self.device_id = device_id
        self.watchdog_s = watchdog_s
        self.serial_port = serial_port  # set: Modbus RTU on this serial device instead of TCP
        self.baudrate = baudrate
        self.u = self.v_safe.copy()
        self.y = np.zeros(self.n)
        self.steps = 0
        self.setpoint_writes = 0
        self.position_reads = 0
        self.requests = 0
        self.watchdog_trips = 0
        self._dirty = False
        self._last_write = time.monotonic()
        self._fail = 0
        self._fail_code = None
        self._delay_n = 0
        self._delay_s = 0.0
        self.delayed_answers = 0
        self._hold: dict[int, int] = {}
        for f_addr, regs in self._encode_setpoints(self.u).items():
            self._hold[f_addr] = regs
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._server: Any = None  # a pymodbus ModbusTcpServer or ModbusSerialServer while listening
        self._wd_handle: asyncio.TimerHandle | None = None

    # ---- register encoding -----------------------------------------------------------------------------
    def _encode_setpoints(self, u) -> dict[int, int]:
        f, wo = self.map.setpoint, self.map.word_order
        out = {}
        for i, a in enumerate(f.addresses):
            for k, r in enumerate(encode_raw(f.type, wo, u[i] * f.scale + f.offset)):
                out[a + k] = r
        return out

    def _decode_setpoints(self) -> np.ndarray:
        f, wo = self.map.setpoint, self.map.word_order
        w = f.width
        return np.array([(decode_raw(f.type, wo, [self._hold.get(a + k, 0) for k in range(w)]) - f.offset)
                         / f.scale for a in f.addresses])

    def _position_regs(self) -> dict[int, int]:
        f, wo = self.map.position, self.map.word_order
        out = {}
        for i, a in enumerate(f.addresses):
            for k, r in enumerate(encode_raw(f.type, wo, (self.y[i] - f.offset) / f.scale)):
                out[a + k] = r
        return out

    def _simdevice(self):
        from pymodbus.simulator import DataType, SimData, SimDevice

        sp, pos = self.map.setpoint, self.map.position

        def block(regs: set[int]) -> list:
            if not regs:  # pymodbus wants every table populated: one unused register
                return [SimData(address=65535, count=1, values=0, datatype=DataType.REGISTERS)]
            lo, hi = min(regs), max(regs)
            return [SimData(address=lo, count=hi - lo + 1, values=0, datatype=DataType.REGISTERS)]

        bits = [SimData(address=0, count=16, values=False, datatype=DataType.BITS)]
        hold = sp.registers() | (pos.registers() if pos.table == "holding" else set())
        inp = pos.registers() if pos.table == "input" else set()
        return SimDevice(id=self.device_id, simdata=(bits, bits, block(hold), block(inp)),
                         action=self._action)

    # ---- the plant behind the registers ------------------------------------------------------------------
    async def _action(self, func_code, start_address, address, count, registers, set_values):
        from pymodbus.constants import ExcCodes

        if not (func_code == 23 and set_values is None):  # FC 23 reaches here twice: write, then read
            self.requests += 1
        if self._delay_n > 0:
            self._delay_n -= 1
            await asyncio.sleep(self._delay_s)
            self.delayed_answers += 1  # a test can wait for the late answer instead of sleeping
        if self._fail > 0:
            self._fail -= 1
            return self._fail_code or ExcCodes.DEVICE_FAILURE
        sp_regs = self.map.setpoint.registers()
        if set_values is not None and func_code in (6, 16, 23):
            touched = False
            for k, v in enumerate(set_values):
                a = address + k
                self._hold[a] = int(v)
                touched = touched or a in sp_regs
            if touched:
                self.setpoint_writes += 1
                self.u = self._decode_setpoints()
                self._dirty = True
                self._last_write = time.monotonic()
            return None
        pos = self.map.position
        table_ok = (func_code == 4) if pos.table == "input" else func_code in (3, 23)
        if set_values is None and table_ok:
            pregs = pos.registers()
            if any(address <= a < address + count for a in pregs):
                self.position_reads += 1
                if self._dirty:
                    self.y = np.asarray(self.plant_step(self.u.copy()), float)
                    self.steps += 1
                    self._dirty = False
                for a, r in self._position_regs().items():
                    registers[a - start_address] = r
        return None

    def _watchdog(self) -> None:
        if self.watchdog_s > 0 and time.monotonic() - self._last_write > self.watchdog_s:
            if not np.array_equal(self.u, self.v_safe):
                self.watchdog_trips += 1
                self.u = self.v_safe.copy()
                self._dirty = True
        if self._loop is not None:
            self._wd_handle = self._loop.call_later(0.01, self._watchdog)

    # ---- lifecycle ---------------------------------------------------------------------------------------
    def start(self) -> ModbusDeviceEmulator:
        ready = threading.Event()
        self._loop = asyncio.new_event_loop()

        def run():
            asyncio.set_event_loop(self._loop)
            ready.set()
            self._loop.run_forever()

        self._thread = threading.Thread(target=run, name="modbus-device-emulator", daemon=True)
        self._thread.start()
        ready.wait(5.0)
        self._call(self._listen(), 10.0)
        self._loop.call_soon_threadsafe(self._watchdog)
        return self

    def _call(self, coro, timeout: float):
        assert self._loop is not None, "start() first"
        return asyncio.run_coroutine_threadsafe(coro, self._loop).result(timeout)

    async def _listen(self) -> None:
        from pymodbus.server import ModbusSerialServer, ModbusTcpServer

        if self.serial_port is not None:
            rtu = ModbusSerialServer(self._simdevice(), port=self.serial_port, baudrate=self.baudrate)
            await rtu.serve_forever(background=True)
            self._server = rtu
            return
        last = None
        for _ in range(50):  # the port may linger briefly after go_away()
            server = ModbusTcpServer(self._simdevice(), address=(self.host, self.port))
            try:
                await server.serve_forever(background=True)
            except RuntimeError as exc:
                last = exc
                await asyncio.sleep(0.1)
                continue
            self._server = server
            if self.port == 0:
                self.port = server.transport.sockets[0].getsockname()[1]  # type: ignore[attr-defined]
            return
        raise RuntimeError(f"modbus emulator: cannot listen on {self.host}:{self.port}: {last}")

    async def _shutdown(self) -> None:
        if self._server is not None:
            await self._server.shutdown()
            self._server = None

    async def _cancel_all(self) -> None:
        tasks = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)

    def go_away(self) -> None:
        """Stop listening and drop every connection (the controller was power-cycled)."""
        self._call(self._shutdown(), 10.0)

    def come_back(self) -> None:
        self._call(self._listen(), 15.0)

    def stop(self) -> None:
        if self._loop is None:
            return
        with contextlib.suppress(Exception):
            self._call(self._shutdown(), 10.0)
        with contextlib.suppress(Exception):
            self._call(self._cancel_all(), 10.0)
        if self._wd_handle is not None:
            self._loop.call_soon_threadsafe(self._wd_handle.cancel)
        self._loop.call_soon_threadsafe(self._loop.stop)
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self._loop.close()
        self._loop = None
        self._thread = None

    def __enter__(self) -> ModbusDeviceEmulator:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # ---- faults ------------------------------------------------------------------------------------------
    def fail_next(self, n: int = 1, code=None) -> None:
        """The next ``n`` register accesses answer with a Modbus exception (default DEVICE_FAILURE)."""
        self._fail_code = code
        self._fail = n

    def delay_next(self, n: int, seconds: float) -> None:
        """The next ``n`` register accesses are answered ``seconds`` late."""
        self._delay_s = seconds
        self._delay_n = n

    @property
    def address(self) -> str:
        return self.serial_port if self.serial_port is not None else f"{self.host}:{self.port}"
