"""The PLC's side of the map over pymodbus' client: what ``pinspect plc-sim`` drives the handshake with.

Decoding goes through ``service.modbus.registers`` (not the server's code), so a
mismatch between the map and the server shows up here as wrong values.
"""

from __future__ import annotations

import asyncio
import time

from pymodbus.client import AsyncModbusTcpClient
from pymodbus.exceptions import ModbusException

from service.core.errors import UserError
from service.modbus import registers as R
from service.modbus.registers import Status


class LinkError(Exception):
    """The device did not answer or answered with an exception."""


# between STATUS polls: a fast PLC task's scan.  Polling as fast as loopback answers kept a device in
# the same process (the demo, the benchmarks) so busy serving requests that inspection ran 3-4x slower.
POLL_S = 0.002


class PlcClient:
    """A Modbus TCP master for the device's map; ``word_order`` must match the device's config."""

    def __init__(self, host: str, port: int, *, unit_id: int = 1, word_order: str = "big", timeout_s: float = 2.0,
                 poll_s: float = POLL_S):
        self.host, self.port, self.unit_id, self.word_order = host, port, unit_id, word_order
        self.poll_s = poll_s
        self._client = AsyncModbusTcpClient(host, port=port, timeout=timeout_s, retries=0)

    async def __aenter__(self) -> "PlcClient":
        if not await self._client.connect():
            self._client.close()
            raise UserError(f"cannot connect to a Modbus server at {self.host}:{self.port}")
        return self

    async def __aexit__(self, *exc) -> None:
        self._client.close()

    async def read(self, address: int, count: int) -> list[int]:
        try:
            r = await self._client.read_holding_registers(address, count=count, device_id=self.unit_id)
        except ModbusException as e:
            raise LinkError(f"read {address}+{count}: {e}") from None
        if r.isError():
            raise LinkError(f"read {address}+{count}: exception {r}")
        return list(r.registers)

    async def write(self, address: int, values: list[int]) -> None:
        try:
            r = await self._client.write_registers(address, values, device_id=self.unit_id)
        except ModbusException as e:
            raise LinkError(f"write {address}: {e}") from None
        if r.isError():
            raise LinkError(f"write {address}: exception {r}")

    async def status(self) -> Status:
        return Status((await self.read(R.BY_NAME["STATUS"].address, 1))[0])

    async def control(self, bits: int, *, recipe: int | None = None, tag: int | None = None) -> None:
        """Write CONTROL, and in the same request RECIPE and CYCLE_TAG when given (FC16)."""
        if tag is not None:
            rec = recipe if recipe is not None else (await self.read(1, 1))[0]
            await self.write(0, [bits, rec, *R.encode(R.BY_NAME["CYCLE_TAG"], tag, self.word_order)])
        elif recipe is not None:
            await self.write(0, [bits, recipe])
        else:
            await self.write(0, [bits])

    async def wait_for(self, *, on: Status = Status(0), off: Status = Status(0), timeout_s: float) -> Status:
        """Poll STATUS every ``poll_s`` until all ``on`` bits are set and ``off`` bits clear."""
        deadline = time.monotonic() + timeout_s
        while True:
            s = await self.status()
            if (s & on) == on and not (s & off):
                return s
            if time.monotonic() > deadline:
                raise LinkError(f"timeout after {timeout_s} s waiting for on={on!r} off={off!r}; STATUS={s!r}")
            await asyncio.sleep(self.poll_s)

    async def device_block(self) -> dict:
        """The whole device block (100-165), decoded by name."""
        start, end = R.DEVICE_BLOCK
        regs = await self.read(start, end - start)
        out = {f.name: R.read_block(regs, start, f.name, self.word_order) for f in R.FIELDS if f.address >= start}
        for name, bitmap in (("PINS_OK", "PIN_OK_0"), ("PINS_CHECKED", "PIN_CHECKED_0")):
            first = R.BY_NAME[bitmap].address - start
            out[name] = R.pins_from_bitmap(regs[first : first + 8])
        return out
