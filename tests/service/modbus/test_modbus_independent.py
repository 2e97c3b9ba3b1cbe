"""The map checked by masters that share no code with the server: hand-built frames and Debian's mbpoll.

Off-by-one addressing and word order are the classic Modbus bugs; pymodbus on
both sides would hide a shared mistake, so these masters encode every request
themselves.  Also: malformed and oversized requests, a client that leaves
mid-cycle, and 100 clients at once; the daemon must keep serving after each.
"""

import asyncio
import shutil
import socket
import struct
import subprocess

import pytest
from bundle_support import make_bundle
from daemon_support import factory, port_of, running, write_config
from modbus_support import RawModbusTcp

from service.modbus.plc_sim import run_plc_sim

READY, TRIGGER_ACK, BUSY, RESULT_VALID, ACCEPT, ONLINE = 1, 2, 4, 8, 32, 512


def _cfg(tmp_path, **extra):
    bundle = make_bundle(tmp_path / "p.pinb")
    return write_config(tmp_path, {"recipes": [{"number": 1, "bundle": str(bundle)}], "startup_recipe": 1, **extra}, frames=(123,))


def _float(hi: int, lo: int) -> float:
    return struct.unpack(">f", struct.pack(">HH", hi, lo))[0]


def _raw_handshake(port: int) -> dict:
    c = RawModbusTcp(port)
    try:
        test = c.read(132, 4)
        test_fc4 = c.read(132, 4, fc=4)
        c.write(2, [0, 99])  # CYCLE_TAG = 99
        c.write(0, [1])  # TRIGGER
        for _ in range(2000):
            status = c.read(100, 1)[0]
            if status & RESULT_VALID:
                break
        block = c.read(100, 48)
        c.write(0, [0])
        c.write(0, [2])  # RESULT_ACK
        after_ack = c.read(100, 1)[0]
        c.write(0, [0])
        refused = {
            "write_status": c.exception_of(struct.pack(">BHH", 6, 100, 1)),
            "write_across_block": c.exception_of(struct.pack(">BHHBHH", 16, 4, 2, 4, 0, 0)),
            "read_gap": c.exception_of(struct.pack(">BHH", 3, 50, 1)),
            "read_past_end": c.exception_of(struct.pack(">BHH", 3, 160, 9)),
            "write_coil": c.exception_of(struct.pack(">BHH", 5, 0, 0xFF00)),
        }
        return {"test": test, "test_fc4": test_fc4, "block": block, "after_ack": after_ack, "refused": refused}
    finally:
        c.close()


def test_raw_client_sees_the_design_addresses_and_drives_the_handshake(tmp_path):
    cfg = _cfg(tmp_path)

    async def main():
        async with running(cfg, inspector_factory=factory()) as d:
            return await asyncio.to_thread(_raw_handshake, port_of(d))

    r = asyncio.run(main())
    assert r["test"] == [0x3F80, 0x0000, 0x0102, 0x0304] == r["test_fc4"]
    b = r["block"]  # index = address - 100
    assert b[0] & (RESULT_VALID | ACCEPT | ONLINE | READY) == RESULT_VALID | ACCEPT | ONLINE | READY
    assert b[2] == 1 and b[5] == 1 and b[6] == 0  # ACTIVE_RECIPE, RESULT_ID, RESULT_CODE accept
    assert _float(b[10], b[11]) == pytest.approx(1.23, abs=1e-6)  # DX_MM at 110-111
    assert _float(b[12], b[13]) == -0.5 and _float(b[14], b[15]) == 1.25
    assert (b[20] << 16 | b[21]) == 99  # CYCLE_TAG echo at 120-121
    assert b[22] == 123 and b[23] == 0x10000 - 50 and b[24] == 125  # int16 x0.01 at 122-124
    assert (b[26] << 16 | b[27]) == 1230  # DX int32 x0.001 at 126-127
    assert b[40] == 0b1111  # PIN_OK bitmap at 140
    assert not r["after_ack"] & RESULT_VALID
    assert r["refused"] == {"write_status": 2, "write_across_block": 2, "read_gap": 2, "read_past_end": 2, "write_coil": 1}


@pytest.mark.skipif(shutil.which("mbpoll") is None, reason="Debian package mbpoll not installed")
def test_mbpoll_reads_test_values_and_drives_the_handshake(tmp_path):
    cfg = _cfg(tmp_path)

    def mbpoll(port, *args, write=None):
        cmd = ["mbpoll", "-1", "-q", "-a", "1", "-p", str(port), "-0", "-B", *args, "127.0.0.1"]
        cmd += [] if write is None else [str(write)]  # values to write follow the host
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=10)
        assert out.returncode == 0, out.stdout + out.stderr
        return out.stdout

    def values(text):
        return [line.split(":", 1)[1].strip() for line in text.splitlines() if line.startswith("[")]

    def session(port):
        f32 = values(mbpoll(port, "-r", "132", "-t", "4:float"))
        u32 = values(mbpoll(port, "-r", "134", "-t", "4:int"))
        status = values(mbpoll(port, "-r", "100", "-t", "4:hex"))
        mbpoll(port, "-r", "2", "-t", "4:int", write=77)  # CYCLE_TAG (32-bit, big-endian words)
        mbpoll(port, "-r", "0", "-t", "4", write=1)  # TRIGGER
        for _ in range(100):
            st = int(values(mbpoll(port, "-r", "100", "-t", "4"))[0])
            if st & RESULT_VALID:
                break
        dx = values(mbpoll(port, "-r", "110", "-t", "4:float"))
        tag = values(mbpoll(port, "-r", "120", "-t", "4:int"))
        mbpoll(port, "-r", "0", "-t", "4", write=0)
        mbpoll(port, "-r", "0", "-t", "4", write=2)  # RESULT_ACK
        after = int(values(mbpoll(port, "-r", "100", "-t", "4"))[0])
        return f32, u32, status, st, dx, tag, after

    async def main():
        async with running(cfg, inspector_factory=factory()) as d:
            return await asyncio.to_thread(session, port_of(d))

    f32, u32, status, st, dx, tag, after = asyncio.run(main())
    assert float(f32[0]) == 1.0 and int(u32[0]) == 0x01020304
    assert int(status[0], 16) & (ONLINE | READY) == ONLINE | READY
    assert st & RESULT_VALID and st & ACCEPT
    assert float(dx[0]) == pytest.approx(1.23, abs=1e-5) and int(tag[0]) == 77
    assert not after & RESULT_VALID


@pytest.mark.skipif(shutil.which("mbpoll") is None, reason="Debian package mbpoll not installed")
def test_mbpoll_reads_unit_255(tmp_path):
    """A master that addresses the device by IP with unit id 0xFF (mbpoll -a 255) gets answers, not timeouts."""
    cfg = _cfg(tmp_path)

    def session(port):
        cmd = ["mbpoll", "-1", "-q", "-a", "255", "-p", str(port), "-0", "-B", "-r", "100", "-t", "4", "-c", "3",
               "-o", "1", "127.0.0.1"]
        return subprocess.run(cmd, capture_output=True, text=True, timeout=10)

    async def main():
        async with running(cfg, inspector_factory=factory()) as d:
            return await asyncio.to_thread(session, port_of(d))

    out = asyncio.run(main())
    assert out.returncode == 0, out.stdout + out.stderr
    values = [int(line.split(":", 1)[1]) for line in out.stdout.splitlines() if line.startswith("[")]
    assert len(values) == 3 and values[0] & ONLINE and values[2] == 1  # STATUS .. ACTIVE_RECIPE 1


def test_garbage_oversized_and_vanishing_clients_do_not_stop_the_daemon(tmp_path):
    cfg = _cfg(tmp_path)

    def abuse(port):
        with socket.create_connection(("127.0.0.1", port), timeout=2) as s:
            s.sendall(b"\xde\xad\xbe\xef" * 64)  # not Modbus at all
        c = RawModbusTcp(port)
        try:
            oversized = c.exception_of(struct.pack(">BHH", 3, 100, 200))  # > 125 registers
        finally:
            c.close()
        with socket.create_connection(("127.0.0.1", port), timeout=2) as s:  # half a frame, then gone
            s.sendall(struct.pack(">HHHB", 1, 0, 6, 1) + b"\x03\x00")
        c = RawModbusTcp(port)
        c.write(0, [1])  # trigger, then vanish mid-cycle
        c.close()
        return oversized

    async def main():
        async with running(cfg, inspector_factory=factory(delay_s=0.05)) as d:
            oversized = await asyncio.to_thread(abuse, port_of(d))
            out = await run_plc_sim("127.0.0.1", port_of(d), cycles=2)
            return oversized, out

    oversized, out = asyncio.run(main())
    assert oversized == 3  # ILLEGAL_DATA_VALUE, as the spec says (pymodbus 3.16's server answered 1)
    assert out["ok"], out
    assert [c["code_name"] for c in out["cycles"]] == ["accept", "accept"]


def test_a_hundred_clients_at_once_within_the_connection_limit(tmp_path):
    cfg = _cfg(tmp_path, modbus={"max_connections": 101, "max_connections_per_source": 101})  # test_attacks: beyond

    async def client(port):
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
        writer.write(struct.pack(">HHHBBHH", 1, 0, 6, 1, 3, 132, 2))
        await writer.drain()
        reply = await asyncio.wait_for(reader.readexactly(13), 5)
        writer.close()
        await writer.wait_closed()
        return struct.unpack(">HH", reply[9:13])

    async def main():
        async with running(cfg, inspector_factory=factory()) as d:
            replies = await asyncio.gather(*(client(port_of(d)) for _ in range(100)))
            out = await run_plc_sim("127.0.0.1", port_of(d), cycles=1)
            return replies, out

    replies, out = asyncio.run(main())
    assert replies == [(0x3F80, 0)] * 100
    assert out["ok"]
