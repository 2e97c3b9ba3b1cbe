"""Issue 20 as an attacker on the network sees it: raw frames over real sockets against the running daemon.

Every test drives the real daemon (config loader, TCP server on loopback,
replay camera, state folder) with masters that share no code with the server
(``modbus_support``), or with pymodbus' client through ``plc-sim`` as the PLC.
Other hosts are other loopback addresses (127.0.0.2, ...): Linux routes all of
127/8 to lo, so a test can be a PLC and an intruder at once.
"""

import asyncio
import json
import logging
import resource
import socket
import struct
import sys
import time
import types

import numpy as np
import pytest
from bundle_support import arrays, make_bundle, manifest, write_bundle
from daemon_support import factory, port_of, running, wait_until, write_config, write_frames
from flood_support import Flood, assert_plc_unharmed, flood_at_fd_limit, raise_fd_limit
from modbus_support import RawModbusTcp, frame, read_pdu, write_pdu

from service.core.errors import UserError
from service.daemon.teach import offset_from_nominal
from service.modbus import tcp
from service.modbus.client import PlcClient
from service.modbus.events import ProtocolEvents
from service.modbus.plc_sim import run_plc_sim
from service.modbus.registers import Control, ErrorCode, Status
from service.modbus.tcp import GRACE_CONNECTIONS, GRACE_S

INTRUDER = "127.0.0.2"
NETWORK = {"write_allow": ["127.0.0.1"], "read_allow": ["127.0.0.0/8"]}  # the PLC writes, the rest of 127/8 reads


def _cfg(tmp_path, frames=(123,), **modbus):
    bundle = make_bundle(tmp_path / "p.pinb")
    extra = {"recipes": [{"number": 1, "bundle": str(bundle)}], "startup_recipe": 1, "modbus": modbus}
    return write_config(tmp_path, extra, frames=frames)


def _serve(cfg, body, **kwargs):
    """Run ``body(daemon, port)`` (blocking socket code, on a thread) against a started daemon."""

    async def main():
        async with running(cfg, inspector_factory=kwargs.pop("inspector_factory", factory()), **kwargs) as d:
            return await asyncio.to_thread(body, d, port_of(d))

    return asyncio.run(main())


def _closed_by_server(sock: socket.socket, timeout_s: float = 2.0) -> bool:
    sock.settimeout(timeout_s)
    try:
        return sock.recv(1) == b""
    except ConnectionResetError:
        return True
    except (socket.timeout, BlockingIOError):
        return False


# --- framing -------------------------------------------------------------------------------------
def test_pipelined_requests_in_one_segment_are_all_executed_and_answered_in_order(tmp_path):
    def body(d, port):
        c = RawModbusTcp(port)
        try:
            c.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            two = frame(1, struct.pack(">BHH", 6, 1, 7)) + frame(2, write_pdu(2, [0, 4242]))  # RECIPE, then CYCLE_TAG
            c.sock.send(two + frame(3, read_pdu(1, 3)))  # one send: one segment on loopback
            replies = [c.reply() for _ in range(3)]
            c.sock.send(frame(4, read_pdu(132, 2))[:5])  # a frame in two pieces
            time.sleep(0.05)
            c.sock.send(frame(4, read_pdu(132, 2))[5:])
            return replies, c.reply()
        finally:
            c.close()

    replies, split = _serve(_cfg(tmp_path), body)
    assert [tid for tid, _, _ in replies] == [1, 2, 3]
    assert replies[0][2] == struct.pack(">BHH", 6, 1, 7) and replies[1][2] == struct.pack(">BHH", 16, 2, 2)
    assert replies[2][2] == struct.pack(">BB3H", 3, 6, 7, 0, 4242)  # both writes were applied
    assert split == (4, 1, struct.pack(">BBHH", 3, 4, 0x3F80, 0))


def test_a_frame_with_a_protocol_id_is_dropped_and_the_connection_keeps_serving(tmp_path):
    def body(d, port):
        c = RawModbusTcp(port)
        try:
            c.sock.sendall(frame(1, write_pdu(1, [9]), protocol=1) + frame(2, read_pdu(1, 1)))
            return c.reply()
        finally:
            c.close()

    assert _serve(_cfg(tmp_path), body) == (2, 1, struct.pack(">BBH", 3, 2, 0))  # answered; RECIPE not written


def test_a_length_that_cannot_be_modbus_closes_only_that_connection(tmp_path):
    def body(d, port):
        plc = RawModbusTcp(port)
        bad = RawModbusTcp(port)
        try:
            bad.sock.sendall(struct.pack(">HHHB", 1, 0, 300, 1) + b"\x03" * 20)
            return _closed_by_server(bad.sock), plc.read(132, 2)
        finally:
            plc.close(), bad.close()

    closed, values = _serve(_cfg(tmp_path), body)
    assert closed and values == [0x3F80, 0]


def test_a_master_that_does_not_read_its_answers_is_not_read_from_either(tmp_path):
    def body(d, port):
        c = RawModbusTcp(port)
        c.sock.settimeout(1.0)
        requests = frame(1, read_pdu(100, 48)) * 1000  # 12 kB asking for 105 kB of answers
        sent = 0
        try:
            while sent < 100_000_000:
                c.sock.sendall(requests)
                sent += len(requests)
        except socket.timeout:  # the server stopped reading
            pass
        [conn] = d.endpoint.tcp.connections
        buffered = conn.transport.get_write_buffer_size()
        other = RawModbusTcp(port)
        try:
            return sent, buffered, other.read(132, 2)
        finally:
            other.close(), c.close()

    sent, buffered, other = _serve(_cfg(tmp_path), body)
    assert sent < 20_000_000 and buffered < 128 * 1024, (sent, buffered)
    assert other == [0x3F80, 0]


# --- what is answered, and how --------------------------------------------------------------------
_EXCEPTIONS = [
    (read_pdu(100, 0), 3), (read_pdu(100, 126), 3), (read_pdu(100, 0, fc=4), 3), (read_pdu(100, 1) + b"\x00", 3),
    (struct.pack(">BHHB", 16, 0, 0, 0), 3), (struct.pack(">BHHBH", 16, 0, 2, 2, 1), 3), (struct.pack(">BHH", 16, 0, 1), 3),
    (struct.pack(">BHH", 6, 0, 1) + b"\x00", 3), (read_pdu(50, 1), 2), (read_pdu(160, 9), 2), (read_pdu(4, 2), 2),
    (struct.pack(">BHH", 6, 100, 1), 2), (write_pdu(4, [0, 0]), 2),
    *((bytes([fc]) + b"\x00\x00\x00\x01", 1) for fc in (1, 2, 5, 7, 8, 11, 12, 15, 17, 20, 22, 23, 24, 43, 0x80, 0x83, 0xFF)),
]


def test_exception_codes_follow_the_spec_and_only_the_four_function_codes_are_implemented(tmp_path, log_bytes):
    def body(d, port):
        c = RawModbusTcp(port)
        try:
            got = [c.request(pdu) for pdu, _ in _EXCEPTIONS]
            return got, c.read(100, 1)[0]
        finally:
            c.close()

    got, status = _serve(_cfg(tmp_path), body)
    assert got == [bytes([pdu[0] | 0x80, code]) for pdu, code in _EXCEPTIONS]
    assert status & Status.ONLINE and not status & Status.BUSY
    assert "Traceback" not in "\n".join(log_bytes.lines)


def test_other_unit_ids_get_no_answer(tmp_path):
    def body(d, port):
        c = RawModbusTcp(port)
        try:
            c.sock.sendall(frame(1, write_pdu(1, [5]), unit=0) + frame(2, read_pdu(1, 1), unit=7))
            c.sock.settimeout(0.3)
            with pytest.raises(socket.timeout):
                c.reply()
            c.sock.settimeout(3)
            return c.read(1, 1)  # unit 1 on the same connection
        finally:
            c.close()

    assert _serve(_cfg(tmp_path), body) == [0]  # the broadcast write to unit 0 was not applied either


def test_unit_255_is_answered_beside_the_configured_unit_unless_configured_away(tmp_path):
    """The TCP guide's 0xFF (a device addressed by IP) is answered, with 255 in the reply; ``accept_unit_ids: []`` drops it."""
    def body(d, port):
        c = RawModbusTcp(port, unit=255)
        try:
            c.sock.settimeout(0.5)
            try:
                return c.read(132, 2)
            except socket.timeout:
                return None
        finally:
            c.close()

    assert _serve(_cfg(tmp_path / "default"), body) == [0x3F80, 0]
    assert _serve(_cfg(tmp_path / "off", accept_unit_ids=[]), body) is None


# --- who may do what -------------------------------------------------------------------------------
def test_a_read_only_host_can_read_but_not_teach(tmp_path, log_bytes):
    def body(d, port):
        c = RawModbusTcp(port, source=INTRUDER)
        try:
            refused = c.exception_of(struct.pack(">BHH", 6, 0, Control.TEACH_REFERENCE))
            refused_fc16 = c.exception_of(write_pdu(0, [Control.TEACH_REFERENCE]))
            time.sleep(0.1)
            return refused, refused_fc16, c.read(100, 1)[0], c.read(0, 1)[0]
        finally:
            c.close()

    refused, refused_fc16, status, control = _serve(_cfg(tmp_path, frames=(40,), **NETWORK), body)
    assert refused == refused_fc16 == 1 and control == 0
    assert status & Status.READY and not status & (Status.BUSY | Status.TEACH_DONE)
    assert not (tmp_path / "state" / "teach" / "recipe-1.json").exists()
    assert any(f"{INTRUDER}:" in line and "modbus.write_allow" in line for line in log_bytes.lines)


def test_a_host_in_neither_list_is_closed_at_once(tmp_path):
    def body(d, port):
        s = socket.create_connection(("127.0.0.1", port), timeout=2, source_address=("127.0.0.9", 0))
        with s:
            s.sendall(frame(1, read_pdu(100, 1)))
            return _closed_by_server(s)

    assert _serve(_cfg(tmp_path, write_allow=["127.0.0.1"], read_allow=["127.0.0.2"]), body)


def test_teach_and_recipe_load_are_logged_with_their_source_and_a_far_teach_is_refused(tmp_path, log_bytes):
    cfg = _cfg(tmp_path, frames=(150,))  # the scripted part sits at dx 1.5, dy -0.5 mm: 1.58 mm off the grasp

    async def main():
        async with running(cfg, inspector_factory=factory()) as d:
            out = await run_plc_sim("127.0.0.1", port_of(d), cycles=0, recipe=1)
            async with PlcClient("127.0.0.1", port_of(d)) as plc:
                await plc.control(Control.TEACH_REFERENCE)
                await plc.wait_for(on=Status.ERROR, off=Status.BUSY, timeout_s=3)
                return out, await plc.device_block()

    out, b = asyncio.run(main())
    assert out["recipe_load"]["loaded"]
    assert b["ERROR_CODE"] == ErrorCode.TEACH_OUT_OF_RANGE and not Status(b["STATUS"]) & Status.TEACH_DONE
    assert not (tmp_path / "state" / "teach" / "recipe-1.json").exists()
    text = "\n".join(log_bytes.lines)
    assert "recipe load: recipe 1 requested by 127.0.0.1:" in text and "teach: requested by 127.0.0.1:" in text
    assert "lies 1.581 mm and 0.00 deg from the nominal grasp (teach.max_offset_mm 1" in text


def test_teaches_cannot_drift_farther_than_the_limit_from_the_current_reference(tmp_path, log_bytes):
    """Issue 29 case 4: nominal grasp at (0.5, -0.5) mm, limit 0.6 mm; the parts at x 0 and x 1 are each 0.5 mm
    from the nominal but 1.0 mm from each other: the second teach would move every correction by 1.0 mm."""
    doc = manifest("p")
    doc["grasp"]["g_T_obj"][0][3], doc["grasp"]["g_T_obj"][1][3] = 0.5, -0.5
    bundle = write_bundle(tmp_path / "p.pinb", doc, arrays())
    cfg = write_config(tmp_path, {"recipes": [{"number": 1, "bundle": str(bundle)}], "startup_recipe": 1,
                                  "teach": {"max_offset_mm": 0.6}}, frames=(0, 100))
    teach_file = tmp_path / "state" / "teach" / "recipe-1.json"

    async def teach(plc):
        await plc.control(Control.TEACH_REFERENCE)
        await plc.wait_for(off=Status.BUSY, timeout_s=3)
        block = await plc.device_block()
        await plc.control(0)
        await plc.wait_for(off=Status.TEACH_DONE, timeout_s=1)
        return block

    async def main():
        async with running(cfg, inspector_factory=factory()) as d:
            async with PlcClient("127.0.0.1", port_of(d)) as plc:
                first = await teach(plc)
                taught = json.loads(teach_file.read_text())["g_T_obj"]
                second = await teach(plc)
                return first, taught, second, d.recipe.reference_g_T_obj

    first, taught, second, reference = asyncio.run(main())
    assert Status(first["STATUS"]) & Status.TEACH_DONE and np.allclose(np.array(taught)[:2, 3], [0.0, -0.5])
    assert second["ERROR_CODE"] == ErrorCode.TEACH_OUT_OF_RANGE and not Status(second["STATUS"]) & Status.TEACH_DONE
    assert np.allclose(reference, taught) and json.loads(teach_file.read_text())["g_T_obj"] == taught
    text = "\n".join(log_bytes.lines)
    assert "lies 1.000 mm and 0.00 deg from the current reference (teach.max_offset_mm 0.6" in text
    assert ("teach: recipe 1 reference taught by 127.0.0.1:" in text
            and ": nominal grasp -> x 0.000 mm, y -0.500 mm, 0.00 deg (stored in" in text)


def test_the_teach_offset_is_measured_in_the_finger_plane_and_about_the_closing_axis():
    nominal = np.eye(4)
    nominal[:3, 3] = [0.0, 5.0, 0.0]
    bundle = types.SimpleNamespace(manifest={"grasp": {"g_T_obj": nominal.tolist()}})
    c, s = np.cos(np.radians(3.5)), np.sin(np.radians(3.5))
    taught = np.array([[c, -s, 0, 0.6], [s, c, 0, -0.8], [0, 0, 1, 0], [0, 0, 0, 1]]) @ nominal
    shift_mm, turn_deg = offset_from_nominal(bundle, taught)
    assert shift_mm == pytest.approx(1.0) and turn_deg == pytest.approx(3.5)


# --- connections --------------------------------------------------------------------------------
def _cycles_during_flood(d, port: int, *, source: str, n: int = 1100):
    """A new PLC connection per cycle (plc-sim) while ``n`` idle sockets connect from ``source``."""

    async def main():
        flood = Flood(port, n, source)
        await flood.start()
        most = 0
        cycles = []
        while not flood.connected.done() or not cycles:
            out = await run_plc_sim("127.0.0.1", port, cycles=1)
            assert out["ok"], out
            cycles += out["cycles"]
            most = max(most, len(d.endpoint.tcp.connections))
        return cycles, most, await flood.closed()

    return main()


def test_a_flood_of_1100_idle_connections_from_another_host_does_not_disturb_the_plc(tmp_path, log_bytes):
    raise_fd_limit(4096)
    cfg = _cfg(tmp_path, **NETWORK)

    async def main():
        async with running(cfg, inspector_factory=factory()) as d:
            port = port_of(d)
            quiet = [c for _ in range(20) for c in (await run_plc_sim("127.0.0.1", port, cycles=1))["cycles"]]
            t0 = time.perf_counter()
            during, most, closed = await _cycles_during_flood(d, port, source=INTRUDER)
            return quiet, during, most, closed, time.perf_counter() - t0

    quiet, during, most, closed, flood_s = asyncio.run(main())
    assert [c["code_name"] for c in during] == ["accept"] * len(during)  # replay camera and state never starved
    assert most <= 16 and closed >= 1100 - 16
    ms = lambda cs: np.median([c["trigger_to_valid_ms"] for c in cs])  # noqa: E731
    print(f"\nflood of 1100 idle connections in {flood_s:.2f} s: {len(during)} cycles, each on a new connection, "
          f"median {ms(during):.1f} ms, max {max(c['trigger_to_valid_ms'] for c in during):.1f} ms "
          f"(quiet, same way: median {ms(quiet):.1f} ms); at most {most} server connections; "
          f"Modbus log lines {[line.split(': ', 1)[1] for line in log_bytes.lines if ' pinspect.modbus: ' in line]}")
    limit_lines = [line for line in log_bytes.lines if "modbus.max_connections" in line]
    assert 1 <= len(limit_lines) <= 2


def test_a_flood_from_the_plcs_own_address_never_pushes_out_its_working_connection(tmp_path):
    raise_fd_limit(4096)
    cfg = _cfg(tmp_path)

    async def main():
        async with running(cfg, inspector_factory=factory()) as d:
            port = port_of(d)
            quiet = (await run_plc_sim("127.0.0.1", port, cycles=50))["cycles"]
            base = d.cycles
            plc = asyncio.create_task(run_plc_sim("127.0.0.1", port, cycles=250))
            await wait_until(lambda: d.cycles >= base + 3)
            first = d.cycles - base
            flood = Flood(port, 1100, "127.0.0.1")
            await flood.start()
            await flood.connected
            last = d.cycles - base
            out = await plc
            await asyncio.sleep(2 * GRACE_S)  # the newest sockets' grace over: they count against the limits too
            return quiet, out, first, last, await flood.closed()

    quiet, out, first, last, closed = asyncio.run(main())
    assert out["ok"], out.get("error")  # the PLC's connection was never closed
    assert closed >= 1100 - 16
    during = [c["trigger_to_valid_ms"] for c in out["cycles"][first:last + 1]]
    print(f"\nPLC connection during a flood of 1100 idle connections from its own address: {len(during)} cycles, "
          f"median {np.median(during):.1f} ms, max {max(during):.1f} ms "
          f"(quiet: median {np.median([c['trigger_to_valid_ms'] for c in quiet]):.1f} ms)")


def test_a_plc_reconnecting_every_cycle_beside_a_flood_from_its_own_address_loses_no_request(tmp_path):
    """asyncio admits a backlog's worth of connections before it reads any: a PLC connection accepted beside a
    flood's sockets from its own address was closed as that address's least-used one before its first request
    arrived (2 of 1,050 plc-sim reconnects in a clean clone's run; a PLC that sends one 10 ms scan after its
    connection opens lost most of them).  A new write_allow connection's grace (``GRACE_S``) keeps it.  The
    tests' small bundle (every cycle "part not found" in ~1 ms): hundreds of reconnects of each kind."""
    bundle, frames = make_bundle(tmp_path / "p.pinb"), write_frames(tmp_path / "frames", (10, 20, 30))
    quiet, flood, attackers = flood_at_fd_limit(bundle, frames, tmp_path, target="modbus", source="127.0.0.1",
                                                per_connection=1, seconds=15.0, scan_s=0.01)
    assert flood["cycles"] >= 50 and flood["slow_reconnects"] >= 100, flood  # the rule before lost 55 of 625 slow ones
    assert_plc_unharmed("Modbus flood from the PLC's own address, a new PLC connection every cycle", quiet, flood, attackers)


def test_new_connections_in_their_grace_are_bounded_in_number_and_in_time(tmp_path, monkeypatch):
    """A flood of fresh sockets from an address in write_allow (loopback, by default) is held at most
    GRACE_CONNECTIONS beyond the per-source cap, and only for the grace: then it counts against the cap.  The
    grace lengthened to 5 s so that two flood processes at this machine's pace (~70 sockets/s each) reach the
    count."""
    raise_fd_limit(4096)
    cfg = _cfg(tmp_path)
    grace_s = 5.0
    monkeypatch.setattr(tcp, "GRACE_S", grace_s)

    async def main():
        async with running(cfg, inspector_factory=factory()) as d:
            floods = [Flood(port_of(d), 300, "127.0.0.1") for _ in range(2)]
            for flood in floods:
                await flood.start()
            most = 0
            while not all(flood.connected.done() for flood in floods):
                most = max(most, len(d.endpoint.tcp.connections))
                await asyncio.sleep(0.002)
            await asyncio.sleep(2 * grace_s)
            return most, len(d.endpoint.tcp.connections), sum([await flood.closed() for flood in floods])

    most, after, closed = asyncio.run(main())
    print(f"\n600 idle sockets from 127.0.0.1: at most {most} held, {after} after their grace, {closed} closed")
    assert GRACE_CONNECTIONS <= most <= GRACE_CONNECTIONS + 4 and after <= 4 and closed >= 600 - 4, (most, after, closed)


# 16 masters that poll as fast as they can and reconnect at once when closed (another process, as in Flood)
_POLLERS = """
import socket, struct, sys, time
n, port, until, source = int(sys.argv[1]), int(sys.argv[2]), time.monotonic() + float(sys.argv[3]), sys.argv[4]
request = struct.pack(">HHHBBHH", 1, 0, 6, 1, 3, 100, 1)
socks = [None] * n
while time.monotonic() < until:
    for i in range(n):
        try:
            if socks[i] is None:
                socks[i] = socket.create_connection(("127.0.0.1", port), timeout=1, source_address=(source, 0))
            socks[i].sendall(request)
            if not socks[i].recv(64):
                raise ConnectionError
        except OSError:
            socks[i] = None
    time.sleep(0.01)
"""


def test_sixteen_pollers_from_an_allowed_address_cannot_lock_out_a_plc_that_reconnects(tmp_path):
    """Issue 29 case 3: 16 busy pollers from a host in write_allow held every slot. (From the PLC's own address
    nothing tells them from the PLC before it writes: a newcomer there evicts the least used of that address.)"""
    cfg = _cfg(tmp_path, write_allow=["127.0.0.1", "127.0.0.3"])

    async def main():
        async with running(cfg, inspector_factory=factory()) as d:
            port = port_of(d)
            pollers = await asyncio.create_subprocess_exec(sys.executable, "-c", _POLLERS, "16", str(port), "60", "127.0.0.3")
            await wait_until(lambda: len(d.endpoint.tcp.connections) >= 4 and
                             all(c.served for c in d.endpoint.tcp.connections), timeout_s=5)
            await asyncio.sleep(1.0)  # every poller connected (or churned) by now
            t0 = time.monotonic()
            cycles = [await run_plc_sim("127.0.0.1", port, cycles=1) for _ in range(10)]
            print(f"10 cycles in {time.monotonic() - t0:.1f} s beside 16 pollers")
            pollers.kill()
            await pollers.wait()
            return cycles

    cycles = asyncio.run(main())
    assert [c["ok"] for c in cycles] == [True] * 10, [c.get("error") for c in cycles if not c["ok"]]
    assert [c["cycles"][0]["code_name"] for c in cycles] == ["accept"] * 10


def test_a_reconnecting_flood_at_1024_fds_from_a_host_in_no_list_leaves_the_plcs_cycle_intact(led, tmp_path):
    """Issue 29 case 2: at prlimit --nofile=1024 a backlog of 1,024 let ~1,024 sockets in at once, even from a host
    in no list: three processes keep 400 sockets each connecting from 127.0.0.9, reopening each one closed."""
    quiet, flood, attackers = flood_at_fd_limit(led / "led5mm.pinb", led / "set", tmp_path, target="modbus", source="127.0.0.9")
    assert_plc_unharmed("Modbus flood at 1024 fds", quiet, flood, attackers)


@pytest.mark.parametrize("target, source", [("page", "127.0.0.1"), ("modbus", "127.0.0.9")])
def test_a_reconnecting_flood_of_9000_sockets_at_8192_fds_leaves_the_plcs_cycle_intact(led, tmp_path, target, source):
    """Issue 29 case 1 at the unit's own limit: 8,268 idle page connections at 8192 fds made the PLC's next cycle a
    camera fault.  Three processes keep 3,000 sockets each connecting to one port (the page from the PLC's own
    address, Modbus from a host in no list), reopening each one closed, while plc-sim cycles."""
    raise_fd_limit(4096)
    quiet, flood, attackers = flood_at_fd_limit(led / "led5mm.pinb", led / "set", tmp_path, target=target, source=source,
                                                fds=8192, n=3000)
    assert_plc_unharmed(f"{target} flood at 8192 fds from {source}", quiet, flood, attackers)


def test_at_the_limit_read_only_and_unused_connections_go_first(tmp_path):
    def body(d, port):
        plc = RawModbusTcp(port)
        plc.read(100, 1)
        hmi = RawModbusTcp(port, source=INTRUDER)
        hmi.read(100, 1)
        idle_plc = RawModbusTcp(port)  # a second PLC connection that has not asked anything yet
        burst = [RawModbusTcp(port, source="127.0.0.3") for _ in range(20)]
        time.sleep(2 * GRACE_S)  # idle_plc's grace over: it counts against the limit now, and still ranks above a reader
        try:
            survived = {"plc": plc.read(100, 1) is not None, "idle_plc": not _closed_by_server(idle_plc.sock, 0.1)}
            survived["hmi"] = not _closed_by_server(hmi.sock, 0.1)
            survived["burst"] = sum(not _closed_by_server(b.sock, 0.05) for b in burst)
            return survived
        finally:
            for c in (plc, hmi, idle_plc, *burst):
                c.close()

    survived = _serve(_cfg(tmp_path, max_connections=4, **NETWORK), body)
    assert survived == {"plc": True, "idle_plc": True, "hmi": True, "burst": 1}


def test_a_reader_is_refused_when_every_slot_holds_a_working_plc_connection(tmp_path):
    def body(d, port):
        plcs = [RawModbusTcp(port) for _ in range(2)]
        try:
            for p in plcs:
                p.read(100, 1)
            reader = RawModbusTcp(port, source=INTRUDER)
            with reader.sock:
                return _closed_by_server(reader.sock), [p.read(100, 1) is not None for p in plcs]
        finally:
            for p in plcs:
                p.close()

    assert _serve(_cfg(tmp_path, max_connections=2, **NETWORK), body) == (True, [True, True])


def test_idle_connections_are_closed_and_polling_ones_kept(tmp_path):
    def body(d, port):
        idle, busy = RawModbusTcp(port), RawModbusTcp(port)
        try:
            for _ in range(10):
                busy.read(100, 1)
                time.sleep(0.1)
            return _closed_by_server(idle.sock, 0.0), busy.read(100, 1) is not None
        finally:
            idle.close(), busy.close()

    assert _serve(_cfg(tmp_path, idle_timeout_s=0.3), body) == (True, True)


# --- logs -----------------------------------------------------------------------------------------
def test_garbage_costs_a_few_log_lines_and_the_plc_keeps_cycling(tmp_path, log_bytes):
    rng = np.random.default_rng(20)

    def abuse(d, port):
        sent = 0
        while sent < 100_000:  # random bytes, a new connection whenever the server closes one
            with socket.create_connection(("127.0.0.1", port), timeout=2) as s:
                chunk = rng.integers(0, 256, 4096, dtype=np.uint8).tobytes()
                s.sendall(chunk)
                sent += len(chunk)
                _closed_by_server(s, 0.2)
        c = RawModbusTcp(port)
        try:  # well-framed nonsense, 300 each: a protocol id, another unit, an unknown function, a bad count
            bad = [frame(1, read_pdu(100, 1), protocol=7), frame(2, read_pdu(100, 1), unit=9),
                   frame(3, b"\x08\x00\x00\x00\x00"), frame(4, read_pdu(100, 0))]
            c.sock.sendall(b"".join(bad) * 300)
            for _ in range(600):  # the unknown function and the bad count are answered
                c.reply()
            sent += len(b"".join(bad)) * 300
        finally:
            c.close()
        return sent

    cfg = _cfg(tmp_path)

    async def main():
        async with running(cfg, inspector_factory=factory()) as d:
            before = log_bytes.nbytes
            sent = await asyncio.to_thread(abuse, d, port_of(d))
            logged = log_bytes.nbytes - before
            out = await run_plc_sim("127.0.0.1", port_of(d), cycles=2)
            return sent, logged, out, dict(d.endpoint.tcp.events.counts)

    sent, logged, out, counts = asyncio.run(main())
    print(f"\n{sent} bytes of garbage -> {logged} bytes of log ({100_000 * logged / sent:.0f} per 100 KB); events {counts}")
    assert out["ok"] and [c["code_name"] for c in out["cycles"]] == ["accept", "accept"]
    assert logged < 3000 and counts["bad frame"] >= 300 and counts["other unit id"] == 300
    assert "Traceback" not in "\n".join(log_bytes.lines)


def test_events_are_one_line_per_kind_per_interval_with_a_count():
    logger = logging.getLogger("test.modbus.events")
    records = []
    handler = logging.Handler()
    handler.emit = lambda r: records.append(r.getMessage())
    logger.addHandler(handler)

    async def main():
        events = ProtocolEvents(logger, interval_s=0.1)
        for i in range(5):
            events.note("bad frame", f"frame {i}")
        events.note("other unit id", "unit 9")
        await asyncio.sleep(0.15)  # the interval ends: the count of the held-back ones
        await asyncio.sleep(0.1)  # a quiet interval: the window closes
        events.note("bad frame", "frame 5")
        events.note("bad frame", "frame 6")
        events.close()

    try:
        asyncio.run(main())
    finally:
        logger.removeHandler(handler)
    assert records == ["modbus: frame 0", "modbus: unit 9", "modbus: 4 more bad frame events in 0.1 s, latest: frame 4",
                       "modbus: frame 5", "modbus: 1 more bad frame events, latest: frame 6"]


# --- start-up mistakes ------------------------------------------------------------------------------
def test_a_port_in_use_is_one_line_with_the_reason(tmp_path, log_bytes):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        cfg = _cfg(tmp_path, port=port)

        async def main():
            async with running(cfg, inspector_factory=factory()):
                pass

        with pytest.raises(UserError) as e:
            asyncio.run(main())
    assert str(e.value) == f"modbus: cannot listen on 127.0.0.1:{port}: address already in use"
    assert not [line for line in log_bytes.lines if " pinspect" in line], log_bytes.lines  # nothing else said


def test_too_many_connections_for_the_file_limit_is_one_line_naming_the_key(tmp_path):
    cfg = _cfg(tmp_path, max_connections=1000)
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (1200, hard))
    try:
        async def main():
            async with running(cfg, inspector_factory=factory()):
                pass

        with pytest.raises(UserError, match=r"^modbus.max_connections: 1000 connections .* the limit is 1200 "):
            asyncio.run(main())
    finally:
        resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))
