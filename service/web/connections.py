"""The page's port budget: who may connect, how many at once, how long idle (issue 29).

aiohttp alone keeps every connection that never sends a request (8,268 idle ones at the unit's
8192 file descriptors left none for the camera and the state files), logs a traceback per bad
request and serves any host.  Every connection here passes ``PageConnections.admit`` first:

- a peer outside ``modbus.write_allow`` and ``modbus.read_allow`` (the same lists Modbus uses) is
  closed at once;
- at ``web.max_connections`` open, or ``web.max_connections_per_source`` from its address, a
  newcomer is closed (the open ones are the page a technician is looking at);
- a connection that sent nothing for ``web.idle_timeout_s`` is closed (more than the 10 s long
  poll: a page that is open asks again before that);
- each of these, and every request error aiohttp reports, is one rate-limited log line
  (``ProtocolEvents``), never a traceback.

The aiohttp handler is wrapped, not changed: ``_Guarded`` passes every call through once admitted.
"""

from __future__ import annotations

import asyncio
import ipaddress
import logging

from service.modbus.events import ProtocolEvents

log = logging.getLogger("pinspect.web")


def peer_address(peer) -> ipaddress.IPv4Address | ipaddress.IPv6Address | None:
    """The peer's address (IPv4-mapped IPv6 as IPv4), None for a peer without one (a Unix socket)."""
    if not peer:
        return None
    ip = ipaddress.ip_address(str(peer[0]).split("%")[0])
    return (ip.ipv4_mapped or ip) if isinstance(ip, ipaddress.IPv6Address) else ip


class PageConnections:
    """The open page connections of one ``PageServer``: admission, per-source counts, the idle sweep."""

    def __init__(self, settings: dict, *, write_allow, read_allow, events: ProtocolEvents):
        self.max_total, self.max_per_source = settings["max_connections"], settings["max_connections_per_source"]
        self.idle_timeout_s = settings["idle_timeout_s"]
        self.write_allow, self.read_allow = tuple(write_allow), tuple(read_allow)
        self.events = events
        self.open: dict["_Guarded", None] = {}
        self._per_source: dict[object, int] = {}
        self._sweeper: asyncio.Task | None = None

    def may_write(self, ip) -> bool:
        """Actions (with the token) only from ``modbus.write_allow``: the hosts that may command the device."""
        return ip is not None and any(ip in n for n in self.write_allow)

    def protocol(self, make_handler):
        """The protocol factory for ``loop.create_server``: aiohttp's handler behind the admission check."""
        return lambda: _Guarded(self, make_handler)

    def admit(self, conn: "_Guarded", ip) -> bool:
        peer = f"{conn.peer[0]}:{conn.peer[1]}" if conn.peer else "?"
        if ip is None or not (self.may_write(ip) or any(ip in n for n in self.read_allow)):
            self.events.note("web refused connection", f"{peer}: not in modbus.write_allow or read_allow: closed")
            return False
        if len(self.open) >= self.max_total:
            self.events.note("web connection limit", f"{peer}: {self.max_total} connections open "
                             "(web.max_connections): closed")
            return False
        if self._per_source.get(ip, 0) >= self.max_per_source:
            self.events.note("web source limit", f"{peer}: {self.max_per_source} connections open from "
                             f"{ip} (web.max_connections_per_source): closed")
            return False
        conn.ip = ip
        self.open[conn] = None
        self._per_source[ip] = self._per_source.get(ip, 0) + 1
        return True

    def forget(self, conn: "_Guarded") -> None:
        if conn in self.open:
            del self.open[conn]
            n = self._per_source.pop(conn.ip) - 1
            if n:
                self._per_source[conn.ip] = n

    def start(self) -> None:
        self._sweeper = asyncio.create_task(self._sweep(), name="web-idle")

    async def stop(self) -> None:
        if self._sweeper is not None:
            self._sweeper.cancel()
            await asyncio.gather(self._sweeper, return_exceptions=True)

    async def _sweep(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            await asyncio.sleep(min(1.0, self.idle_timeout_s / 4))
            now = loop.time()
            for c in [c for c in self.open if now - c.last_s > self.idle_timeout_s]:
                self.events.note("web idle connection", f"{c.peer[0]}:{c.peer[1]}: nothing sent for "
                                 f"{self.idle_timeout_s:g} s (web.idle_timeout_s): closed", level=logging.INFO)
                self.forget(c)
                c.transport.abort()


class _Guarded(asyncio.Protocol):
    """One connection: admitted first, then aiohttp's ``RequestHandler`` gets every call."""

    def __init__(self, connections: PageConnections, make_handler):
        self.connections, self._make_handler = connections, make_handler
        self.inner = None
        self.transport = None
        self.peer = None
        self.ip = None
        self.last_s = 0.0

    def connection_made(self, transport) -> None:
        self.transport, self.peer = transport, transport.get_extra_info("peername")
        self.last_s = asyncio.get_running_loop().time()
        if not self.connections.admit(self, peer_address(self.peer)):
            transport.abort()
            return
        self.inner = self._make_handler()
        self.inner.connection_made(transport)

    def data_received(self, data: bytes) -> None:
        if self.inner is not None:
            self.last_s = asyncio.get_running_loop().time()
            self.inner.data_received(data)

    def eof_received(self):
        return self.inner.eof_received() if self.inner is not None else None

    def connection_lost(self, exc) -> None:
        self.connections.forget(self)
        if self.inner is not None:
            self.inner.connection_lost(exc)

    def pause_writing(self) -> None:
        if self.inner is not None:
            self.inner.pause_writing()

    def resume_writing(self) -> None:
        if self.inner is not None:
            self.inner.resume_writing()


class RequestErrorLog:
    """What aiohttp's request handler logs (``logger=``), as rate-limited one-line events: a bad request line,
    a header too long, an exception in a handler. Never the traceback a flood would multiply."""

    def __init__(self, events: ProtocolEvents):
        self.events = events

    def exception(self, msg, *args, exc_info=None, **_) -> None:
        self.events.note("web request error", f"{msg % args}: {_one_line(exc_info)}")

    def debug(self, msg, *args, exc_info=None, **_) -> None:
        log.debug("web: %s: %s", msg % args, _one_line(exc_info))

    def warning(self, msg, *args, **_) -> None:
        self.events.note("web server", f"{msg % args}")


def _one_line(exc) -> str:
    if not isinstance(exc, BaseException):
        return "error"
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text[:160]}{'...' if len(text) > 160 else ''}"
