"""The daemon's Modbus servers around one ``RegisterImage``: TCP (``service.modbus.tcp``) and optionally RTU.

RTU runs on pymodbus 3.16's serial server: a ``SimDevice`` with two register
blocks (0-4, 100-165; other addresses answer ILLEGAL_ADDRESS) and one async
``action`` that pymodbus awaits before it applies any request (FACTS.md:
subclassed data blocks are silently bypassed in 3.16).  The action hands writes
to the image (which refuses anything outside the PLC block: the master gets an
ILLEGAL_ADDRESS exception reply) and then copies the image into the server's
own registers, so TCP and RTU masters see one state.  The action never awaits:
request handling stays atomic.  A serial port that cannot be opened is logged
once and retried in the background while TCP serves on (a USB adapter plugged
in late must not stop the daemon).
"""

from __future__ import annotations

import asyncio
import logging
from dataclasses import dataclass

from pymodbus.constants import ExcCodes
from pymodbus.server import ModbusSerialServer
from pymodbus.simulator import DataType, SimData, SimDevice

from service.modbus import registers as R
from service.modbus.handshake import RegisterImage
from service.modbus.tcp import ModbusTcpServer, TcpSettings

log = logging.getLogger("pinspect.modbus")

_RTU_RETRY_S = 10.0  # a serial port that failed to open is tried again this often
_READ_FCS = (3, 4)
_WRITE_FCS = (6, 16)


@dataclass(frozen=True)
class RtuSettings:
    """Serial line for Modbus RTU (8 data bits; parity N, E or O)."""

    port: str
    baudrate: int = 19200
    parity: str = "N"
    stopbits: int = 1
    unit_id: int = 1


class ModbusEndpoint:
    """The daemon's Modbus servers around one register image."""

    def __init__(self, image: RegisterImage, tcp: TcpSettings, *, rtu: RtuSettings | None = None):
        self.image = image
        self.tcp = ModbusTcpServer(image, tcp)
        self._rtu = rtu
        self._servers: list = []
        self._rtu_task: asyncio.Task | None = None
        self.tcp_address: tuple[str, int] | None = None

    def _device(self, unit_id: int) -> SimDevice:
        plc, dev = R.PLC_BLOCK, R.DEVICE_BLOCK
        blocks = [
            SimData(plc[0], count=plc[1] - plc[0], datatype=DataType.REGISTERS),
            SimData(dev[0], count=dev[1] - dev[0], datatype=DataType.REGISTERS),
        ]
        return SimDevice(id=unit_id, simdata=blocks, action=self._action)

    async def _action(self, func_code, start_address, address, count, registers, set_values):
        """Runs before pymodbus applies a request: refuse, apply to the image, mirror the image."""
        if func_code not in _READ_FCS + _WRITE_FCS:
            return ExcCodes.ILLEGAL_FUNCTION
        if set_values is not None and not self.image.plc_write(address, list(set_values), source=f"rtu {self._rtu.port}"):
            return ExcCodes.ILLEGAL_ADDRESS
        for lo, hi in (R.PLC_BLOCK, R.DEVICE_BLOCK):
            registers[lo - start_address : hi - start_address] = self.image.regs[lo:hi]
        return None

    async def start(self) -> None:
        """Open the TCP port (and the serial line); raises ``UserError`` (one line) when the port cannot be opened."""
        await self.tcp.start()
        self.tcp_address = self.tcp.address
        t = self.tcp.settings
        log.info("modbus tcp listening on %s:%d (units %s, writes from %s, read-only from %s, at most %d connections)",
                 *self.tcp_address, ", ".join(map(str, sorted(t.unit_ids))),
                 _networks(t.write_allow), _networks(t.read_allow), t.max_connections)
        if self._rtu is not None:
            if not await self._open_rtu(report=True):
                self._rtu_task = asyncio.create_task(self._retry_rtu(), name="modbus-rtu-retry")

    async def _open_rtu(self, *, report: bool) -> bool:
        r = self._rtu
        rtu = ModbusSerialServer(
            self._device(r.unit_id), port=r.port, baudrate=r.baudrate, parity=r.parity, stopbits=r.stopbits
        )
        try:
            await rtu.serve_forever(background=True)
        except RuntimeError:  # the serial port could not be opened (unplugged USB adapter, wrong name)
            if report:
                log.error("modbus rtu: cannot open %s; TCP serves on, retrying every %.0f s", r.port, _RTU_RETRY_S)
            return False
        self._servers.append(rtu)
        log.info("modbus rtu on %s (%d baud, unit %d)", r.port, r.baudrate, r.unit_id)
        return True

    async def _retry_rtu(self) -> None:
        while True:
            await asyncio.sleep(_RTU_RETRY_S)
            if await self._open_rtu(report=False):
                return

    async def stop(self) -> None:
        if self._rtu_task is not None:
            self._rtu_task.cancel()
            await asyncio.gather(self._rtu_task, return_exceptions=True)
        for server in reversed(self._servers):
            await server.shutdown()
        self._servers.clear()
        await self.tcp.stop()


def _networks(networks) -> str:
    return ", ".join(map(str, networks)) or "nobody else"
