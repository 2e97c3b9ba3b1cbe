"""Modbus TCP for the daemon: an asyncio MBAP server with access control and limits (issue 20).

pymodbus 3.16's ``ModbusTcpServer`` is not used for TCP: it executes only the
first of several requests that arrive in one TCP segment (the second write is
silently lost), wedges a connection on a protocol id != 0, answers bad counts
with 01 instead of 03, answers function codes this device does not implement
(diagnostics, device identification, ...), logs a traceback for codes >= 0x80
and a hex dump per garbage frame, answers every unit id, and has no connection
limit, idle timeout or per-client write permission.  The map needs four
function codes (3, 4 read; 6, 16 write), each a few lines against the
``RegisterImage``; RTU stays on pymodbus (``server.py``).

What a connection gets (Modbus Messaging on TCP/IP Implementation Guide V1.0b):

- Bytes are split into MBAP frames and every complete request is answered, in
  order, before the next chunk is read: pipelined requests all execute.  A
  master that does not read its answers is not read from until they are sent.
- A length field outside 2..254 cannot be resynchronised: the connection is
  closed.  A frame with a protocol id != 0 is not Modbus: dropped, unanswered.
- A frame for another unit id is not answered: this device is an end device,
  not a gateway (exceptions 0A/0B are a gateway's), like a serial slave that
  hears another address; the log says which unit was asked for.
- 01 for any other function code, and for writes from a client outside
  ``write_allow`` (to a read-only client the device implements no write);
  03 for a count or byte count the spec does not allow or a PDU of the wrong
  length; 02 for addresses outside the blocks.
- Peers outside ``write_allow`` and ``read_allow`` are closed at once.
- At ``max_connections`` the guide's rule applies: a new connection closes
  the oldest unused one, read-only clients and connections that never sent a
  request first, so a flood of idle sockets never pushes out the polling PLC;
  a read-only newcomer that would rank below every open connection is closed
  instead.  A newcomer from ``write_allow`` is never refused: the PLC that
  reconnects always gets a slot (issue 29: 16 pollers from an allowed address
  locked it out).
- At ``max_connections_per_source`` from one address a newcomer closes that
  address's lowest-ranked connection: no one host (allowed or not) holds every
  slot, and its own flood only churns its own.  A connection that has written
  (the PLC's handshake) ranks above one that only reads (a poller beside it).
  A connection whose first request is already in its socket, not yet read,
  ranks as one in use.
- A new connection from ``write_allow`` has ``GRACE_S`` to send its first
  request before it counts against either limit: asyncio admits a backlog's
  worth of connections before it reads any, and a PLC whose request had not
  arrived yet was closed as its address's least-used socket beside a flood from
  that address (2 of 1,050 reconnects; ~3 % before its waiting request
  counted).  At most ``GRACE_CONNECTIONS`` are in their grace at once (file
  descriptors, counted in the start-up check): beyond, the oldest of the address
  holding the most goes, so a flood of fresh sockets churns its own and never
  locks a PLC out (a newcomer from ``write_allow`` is always admitted: 16
  pollers from an allowed address once held every slot), and one from another
  address never takes the PLC's.
- Connections without a request for ``idle_timeout_s`` are closed.
- The listen backlog is ``BACKLOG``: asyncio accepts that many connections in
  one go, each a file descriptor until it is closed, so a backlog of 1,024 let
  a reconnecting flood fill a 1024-descriptor table (issue 29).  The start-up
  check counts it with the connections and ``FD_RESERVE``.
"""

from __future__ import annotations

import array
import asyncio
import fcntl
import ipaddress
import logging
import os
import resource
import struct
import termios
from dataclasses import dataclass

from service.core.errors import UserError
from service.modbus.events import ProtocolEvents
from service.modbus.handshake import RegisterImage

log = logging.getLogger("pinspect.modbus")

FD_RESERVE = 256  # file descriptors kept for the daemon's own files, camera, state files, log and threads
# the kernel's queue of connections not yet accepted, and how many asyncio accepts at once (file descriptors
# until admitted or closed): every listening socket of the daemon (Modbus, the page) uses it
BACKLOG = 64
GRACE_S = 0.5  # a write_allow connection's time to send its first request before it may rank as idle
GRACE_CONNECTIONS = 4 * BACKLOG  # in their grace at most (each a descriptor beyond the limits): 4 accept batches
_MAX_LENGTH = 254  # MBAP length = unit id + PDU (at most 253 bytes)
_READ_MAX, _WRITE_MAX = 125, 123  # registers per FC3/FC4 read and per FC16 write
ILLEGAL_FUNCTION, ILLEGAL_ADDRESS, ILLEGAL_VALUE = 1, 2, 3

Network = ipaddress.IPv4Network | ipaddress.IPv6Network


@dataclass(frozen=True)
class TcpSettings:
    """The ``modbus:`` keys of the config that shape the TCP server (their defaults: ``service.daemon.config``)."""

    host: str
    port: int
    unit_ids: frozenset[int]  # answered: modbus.unit_id and modbus.accept_unit_ids
    write_allow: tuple[Network, ...]  # may write (FC 6, 16)
    read_allow: tuple[Network, ...]  # may connect and read
    max_connections: int
    idle_timeout_s: float
    max_per_source: int = 4
    other_fds: int = 0  # the page's budget (its connections and backlog), counted in the start-up check

    @classmethod
    def from_config(cls, m: dict, *, other_fds: int = 0) -> "TcpSettings":
        """From the validated ``modbus:`` section (addresses and networks as strings)."""
        return cls(m["host"], m["port"], frozenset((m["unit_id"], *m["accept_unit_ids"])),
                   _networks(m["write_allow"]), _networks(m["read_allow"]),
                   m["max_connections"], m["idle_timeout_s"], m["max_connections_per_source"], other_fds)


def _networks(items: list[str]) -> tuple[Network, ...]:
    return tuple(ipaddress.ip_network(v, strict=False) for v in items)


def _address(peer) -> ipaddress.IPv4Address | ipaddress.IPv6Address:
    ip = ipaddress.ip_address(peer[0].split("%")[0])
    return (ip.ipv4_mapped or ip) if isinstance(ip, ipaddress.IPv6Address) else ip


def _exception(fc: int, code: int) -> bytes:
    return bytes((fc | 0x80, code))


class _Connection(asyncio.Protocol):
    def __init__(self, server: "ModbusTcpServer"):
        self.server = server
        self.transport: asyncio.Transport | None = None
        self.peer = "?"
        self.ip = None
        self.writer = False
        self.wrote = False  # has written (the PLC's handshake does each cycle; a poller only reads)
        self.served = 0
        self.last_s = self.accepted_s = 0.0
        self._buf = bytearray()
        self._paused = False  # our answers wait in the transport: answer nothing more until they are sent

    def connection_made(self, transport) -> None:
        self.transport = transport
        peer = transport.get_extra_info("peername")
        self.peer = f"{peer[0]}:{peer[1]}"
        self.last_s = self.accepted_s = self.server.loop.time()
        self.server.admit(self, _address(peer))

    def connection_lost(self, exc) -> None:
        self.server.forget(self)

    def pause_writing(self) -> None:
        """A master that sends but does not read: stop answering and reading (memory stays at one chunk)."""
        self._paused = True
        self.transport.pause_reading()

    def resume_writing(self) -> None:
        self._paused = False
        self._answer_buffered()
        if not self._paused and not self.transport.is_closing():
            self.transport.resume_reading()

    def close(self) -> None:
        self._buf.clear()
        self.transport.abort()

    def waiting(self) -> bool:
        """Bytes wait in the socket that the loop has not read yet (FIONREAD): a newcomer that has already sent
        its first request, accepted in the same batch as a flood's sockets, before its turn to be read."""
        sock = self.transport.get_extra_info("socket")
        if sock is None or self.transport.is_closing():
            return False
        count = array.array("i", [0])
        try:
            fcntl.ioctl(sock.fileno(), termios.FIONREAD, count)
        except OSError:
            return False
        return count[0] > 0

    def data_received(self, data: bytes) -> None:
        self._buf += data
        self._answer_buffered()

    def _answer_buffered(self) -> None:
        buf = self._buf
        while len(buf) >= 7 and not self._paused and not self.transport.is_closing():
            tid, pid, length, unit = struct.unpack_from(">HHHB", buf)
            if not 2 <= length <= _MAX_LENGTH:
                self.server.events.note("bad frame", f"{self.peer}: MBAP length {length} (2..254): connection closed")
                self.close()
                return
            if len(buf) < 6 + length:
                return
            pdu = bytes(buf[7 : 6 + length])
            del buf[: 6 + length]
            reply = self.server.answer(self, pid, unit, pdu)
            if reply is not None:
                self.transport.write(struct.pack(">HHHB", tid, 0, len(reply) + 1, unit) + reply)


class ModbusTcpServer:
    """Serves ``image`` on ``settings.host:port``; ``await start()`` / ``await stop()``."""

    def __init__(self, image: RegisterImage, settings: TcpSettings, *, events: ProtocolEvents | None = None):
        self.image, self.settings = image, settings
        self.events = events or ProtocolEvents(log)
        self.connections: dict[_Connection, None] = {}  # open, in accept order
        self.address: tuple[str, int] | None = None
        self.loop: asyncio.AbstractEventLoop | None = None
        self._server: asyncio.AbstractServer | None = None
        self._sweeper: asyncio.Task | None = None

    # --- start and stop --------------------------------------------------------------------------
    async def start(self) -> None:
        """Listen; raises ``UserError`` (one line with the reason) when the port cannot be opened."""
        s = self.settings
        soft, _ = resource.getrlimit(resource.RLIMIT_NOFILE)
        need = s.max_connections + GRACE_CONNECTIONS + BACKLOG + s.other_fds + FD_RESERVE
        if soft != resource.RLIM_INFINITY and need > soft:
            raise UserError(f"modbus.max_connections: {s.max_connections} connections with {GRACE_CONNECTIONS} new ones "
                            f"in their grace, {BACKLOG} being accepted, "
                            f"{s.other_fds} for the page and {FD_RESERVE} for the daemon's own files need {need} file "
                            f"descriptors, the limit is {soft} (LimitNOFILE= in the unit)")
        self.loop = asyncio.get_running_loop()
        try:
            self._server = await self.loop.create_server(lambda: _Connection(self), s.host, s.port, reuse_address=True, backlog=BACKLOG)
        except OSError as e:
            raise UserError(f"modbus: cannot listen on {s.host}:{s.port}: {_bind_reason(e)}") from None
        self.address = self._server.sockets[0].getsockname()[:2]
        self._sweeper = asyncio.create_task(self._sweep(), name="modbus-idle")

    async def stop(self) -> None:
        if self._sweeper is not None:
            self._sweeper.cancel()
            await asyncio.gather(self._sweeper, return_exceptions=True)
        if self._server is not None:
            self._server.close()
            for c in list(self.connections):
                c.close()
            await self._server.wait_closed()
        self.events.close()

    # --- connections -----------------------------------------------------------------------------
    def admit(self, conn: _Connection, ip) -> None:
        """Allow-lists, then the grace and the limits (the lowest-ranked connection goes, see the module doc)."""
        s = self.settings
        conn.ip, conn.writer = ip, any(ip in n for n in s.write_allow)
        if not conn.writer and not any(ip in n for n in s.read_allow):
            self.events.note("refused connection", f"{conn.peer}: not in modbus.write_allow or read_allow: closed")
            conn.close()
            return
        now = self.loop.time()
        grace = {c: _in_grace(c, now) for c in self.connections}
        fresh = [c for c, g in grace.items() if g]  # in accept order: the oldest first
        counted = [c for c, g in grace.items() if not g]
        if conn.writer:
            fresh.append(conn)
            if len(fresh) > GRACE_CONNECTIONS:
                by_source: dict[object, list[_Connection]] = {}
                for c in fresh:
                    by_source.setdefault(c.ip, []).append(c)
                victim = max(by_source.values(), key=len)[0]
                self._close_for(victim, conn, "grace limit", f"{GRACE_CONNECTIONS} new connections without a request yet")
        elif len(counted) >= s.max_connections and _rank(min(counted, key=_rank))[:2] > (False, False):
            self.events.note("connection limit", f"{conn.peer}: {s.max_connections} connections open "
                             "(modbus.max_connections), every one ranks above it: closed")
            conn.close()
            return
        else:
            counted.append(conn)
        self.connections[conn] = None
        self._within_limits(counted, conn)

    def _within_limits(self, counted: list[_Connection], newcomer: _Connection | None = None) -> None:
        """Close the lowest-ranked of ``counted`` (the connections past their grace, ``newcomer`` never) until each
        address holds at most ``max_connections_per_source`` and all at most ``max_connections``."""
        s = self.settings
        by_source: dict[object, list[_Connection]] = {}
        for c in counted:
            by_source.setdefault(c.ip, []).append(c)
        for ip, same in by_source.items():
            while len(same) > s.max_per_source:
                victim = min((c for c in same if c is not newcomer), key=_rank)
                same.remove(victim)
                counted.remove(victim)
                self._close_for(victim, newcomer, "source limit", f"{s.max_per_source} connections from {ip} "
                                "(modbus.max_connections_per_source)")
        while len(counted) > s.max_connections:
            victim = min((c for c in counted if c is not newcomer), key=_rank)
            counted.remove(victim)
            self._close_for(victim, newcomer, "connection limit", f"{s.max_connections} connections open "
                            "(modbus.max_connections)")

    def _close_for(self, victim: _Connection, newcomer: _Connection | None, kind: str, key: str) -> None:
        why = f"closed for {newcomer.peer}" if newcomer is not None else "closed as newer ones' grace ended"
        self.events.note(kind, f"{victim.peer} {why}: {key}")
        self.forget(victim)
        victim.close()

    def forget(self, conn: _Connection) -> None:
        self.connections.pop(conn, None)

    async def _sweep(self) -> None:
        """Idle connections closed; and those whose grace ended counted against the limits, as a newcomer would."""
        idle = self.settings.idle_timeout_s
        while True:
            await asyncio.sleep(min(GRACE_S, idle / 4))
            now = self.loop.time()
            self._within_limits([c for c in self.connections if not _in_grace(c, now)])
            for c in [c for c in self.connections if now - c.last_s > idle]:
                self.events.note("idle connection", f"{c.peer}: no request for {idle:g} s (modbus.idle_timeout_s): "
                                 "closed", level=logging.INFO)
                self.forget(c)
                c.close()

    # --- requests --------------------------------------------------------------------------------
    def answer(self, conn: _Connection, pid: int, unit: int, pdu: bytes) -> bytes | None:
        """The reply PDU for one request frame, or None for a frame that gets no answer."""
        if pid != 0:
            self.events.note("bad frame", f"{conn.peer}: protocol id {pid} is not Modbus: dropped")
            return None
        if unit not in self.settings.unit_ids:
            self.events.note("other unit id", f"{conn.peer}: request for unit {unit}, this device answers units "
                             f"{sorted(self.settings.unit_ids)} (modbus.unit_id, accept_unit_ids): not answered")
            return None
        conn.served += 1
        conn.last_s = self.loop.time()
        reply = self._execute(conn, pdu)
        if reply[0] & 0x80:
            self.events.note(f"exception {reply[1]:02x}", f"{conn.peer}: function {pdu[0]} ({pdu[:8].hex(' ')}): "
                             f"exception {reply[1]:02x}")
        return reply

    def _execute(self, conn: _Connection, pdu: bytes) -> bytes:
        fc = pdu[0]
        if fc in (3, 4):
            if len(pdu) != 5:
                return _exception(fc, ILLEGAL_VALUE)
            address, count = struct.unpack_from(">HH", pdu, 1)
            if not 1 <= count <= _READ_MAX:
                return _exception(fc, ILLEGAL_VALUE)
            regs = self.image.read(address, count)
            if regs is None:
                return _exception(fc, ILLEGAL_ADDRESS)
            return struct.pack(f">BB{count}H", fc, 2 * count, *regs)
        if fc not in (6, 16):
            return _exception(fc, ILLEGAL_FUNCTION)
        if not conn.writer:
            self.events.note("read-only client", f"{conn.peer}: write (function {fc}) from a host outside "
                             "modbus.write_allow: refused")
            return _exception(fc, ILLEGAL_FUNCTION)
        if fc == 6:
            if len(pdu) != 5:
                return _exception(fc, ILLEGAL_VALUE)
            address, value = struct.unpack_from(">HH", pdu, 1)
            values = [value]
        else:
            if len(pdu) < 6:
                return _exception(fc, ILLEGAL_VALUE)
            address, count, nbytes = struct.unpack_from(">HHB", pdu, 1)
            if not 1 <= count <= _WRITE_MAX or nbytes != 2 * count or len(pdu) != 6 + nbytes:
                return _exception(fc, ILLEGAL_VALUE)
            values = list(struct.unpack_from(f">{count}H", pdu, 6))
        if not self.image.plc_write(address, values, source=conn.peer):
            return _exception(fc, ILLEGAL_ADDRESS)
        conn.wrote = True
        return pdu if fc == 6 else pdu[:5]


def _in_grace(c: _Connection, now: float) -> bool:
    """A ``write_allow`` connection younger than ``GRACE_S`` that has sent nothing yet: not counted against the
    limits (a PLC that has just reconnected, or a flood's fresh socket)."""
    return c.writer and c.served == 0 and now - c.accepted_s < GRACE_S and not c.waiting()


def _rank(c: _Connection) -> tuple:
    """Lowest goes first at the connection limit: read-only, never written (a poller, not the PLC's handshake),
    never used, longest unused.  A connection whose first request is waiting in its socket, not yet read
    (``_Connection.waiting``), ranks as one in use now."""
    if c.served == 0 and c.waiting():
        return (c.writer, c.wrote, True, c.server.loop.time())
    return (c.writer, c.wrote, c.served > 0, c.last_s)


def _bind_reason(e: OSError) -> str:
    reason = os.strerror(e.errno).lower() if e.errno and e.errno > 0 else str(e)
    if e.errno == 13:
        reason += " (ports below 1024 need CAP_NET_BIND_SERVICE or root)"
    elif e.errno == 99:
        reason += " (no interface of this machine has that address: modbus.host)"
    return reason
