"""Modbus RTU on a serial line, over a pseudo-terminal pair: the daemon's RTU server opens the pty's
slave side with pyserial; the test is the master on the other side and builds every RTU frame
(address, PDU, CRC-16) itself.  What a real RS-485 line adds (baud timing, echo, bus turnaround)
is not covered here.
"""

import asyncio
import os
import select
import struct
import termios
import tty

import pytest
from bundle_support import make_bundle
from daemon_support import factory, running, write_config

pytest.importorskip("serial")

UNIT = 7
RESULT_VALID, ACCEPT = 8, 32


def crc16(data: bytes) -> bytes:
    crc = 0xFFFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
    return struct.pack("<H", crc)


class RtuMaster:
    def __init__(self, fd: int):
        self.fd = fd

    def _read(self, n: int, timeout_s: float = 2.0) -> bytes:
        data = b""
        while len(data) < n:
            ready, _, _ = select.select([self.fd], [], [], timeout_s)
            if not ready:
                raise TimeoutError(f"RTU reply: got {data!r}, wanted {n} bytes")
            data += os.read(self.fd, n - len(data))
        return data

    def request(self, pdu: bytes, reply_len: int) -> bytes:
        frame = bytes([UNIT]) + pdu
        os.write(self.fd, frame + crc16(frame))
        head = self._read(2)
        if head[1] & 0x80:
            reply = head + self._read(3)
        else:
            reply = head + self._read(reply_len - 2)
        assert crc16(reply[:-2]) == reply[-2:], f"bad CRC in {reply!r}"
        assert reply[0] == UNIT
        return reply[1:-2]

    def read(self, address: int, count: int) -> list[int]:
        pdu = self.request(struct.pack(">BHH", 3, address, count), 5 + 2 * count)
        assert pdu[0] == 3, f"exception {pdu!r}"
        return list(struct.unpack(f">{count}H", pdu[2:]))

    def write(self, address: int, value: int) -> bytes:
        return self.request(struct.pack(">BHH", 6, address, value), 8)


def test_rtu_handshake_over_a_pty(tmp_path):
    master, slave = os.openpty()
    tty.setraw(master)
    attrs = termios.tcgetattr(master)
    attrs[3] &= ~termios.ECHO
    termios.tcsetattr(master, termios.TCSANOW, attrs)
    bundle = make_bundle(tmp_path / "p.pinb")
    cfg = write_config(
        tmp_path,
        {
            "recipes": [{"number": 1, "bundle": str(bundle)}],
            "startup_recipe": 1,
            "modbus": {"rtu": {"port": os.ttyname(slave), "baudrate": 115200, "unit_id": UNIT}},
        },
        frames=(123,),
    )

    def session():
        m = RtuMaster(master)
        test = m.read(132, 4)
        m.write(0, 1)  # TRIGGER
        for _ in range(200):
            status = m.read(100, 1)[0]
            if status & RESULT_VALID:
                break
        dx = m.read(110, 2)
        m.write(0, 0)
        refused = m.write(100, 1)
        return test, status, dx, refused

    async def main():
        async with running(cfg, inspector_factory=factory()):
            return await asyncio.to_thread(session)

    try:
        test, status, dx, refused = asyncio.run(main())
    finally:
        os.close(master)
        os.close(slave)
    assert test == [0x3F80, 0, 0x0102, 0x0304]
    assert status & RESULT_VALID and status & ACCEPT
    assert struct.unpack(">f", struct.pack(">HH", *dx))[0] == pytest.approx(1.23, abs=1e-6)
    assert refused == bytes([0x86, 2])  # write to the device block: ILLEGAL_ADDRESS


def test_a_serial_port_that_cannot_be_opened_leaves_tcp_serving(tmp_path, caplog):
    from daemon_support import port_of

    from service.modbus.plc_sim import run_plc_sim

    cfg = write_config(tmp_path, {"modbus": {"rtu": {"port": str(tmp_path / "ttyNOPE")}}})

    async def main():
        async with running(cfg, inspector_factory=factory()) as d:
            return await run_plc_sim("127.0.0.1", port_of(d), cycles=1)

    out = asyncio.run(main())
    assert out["ok"] and out["cycles"][0]["code_name"] == "no_recipe"
    assert [r.getMessage() for r in caplog.records if r.name == "pinspect.modbus" and r.levelname == "ERROR"] == [
        f"modbus rtu: cannot open {tmp_path / 'ttyNOPE'}; TCP serves on, retrying every 10 s"
    ]
