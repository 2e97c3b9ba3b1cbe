"""Issue 29 against the page's port, as an attacker on the cell network: the real daemon and its aiohttp server.

Other hosts are other loopback addresses (127.0.0.2, ...): Linux routes all of 127/8 to lo.
Floods come from other processes (``flood_support``) while plc-sim cycles on Modbus.
"""

import asyncio
import socket

import aiohttp
from bundle_support import make_bundle
from daemon_support import factory, running, wait_until, write_config
from flood_support import assert_plc_unharmed, flood_at_fd_limit

TOKEN = "s3cret-token-for-the-cell"
INTRUDER = "127.0.0.2"


def _config(tmp_path, modbus=None, **web):
    bundle = make_bundle(tmp_path / "p.pinb")
    return write_config(tmp_path, {"recipes": [{"number": 1, "bundle": str(bundle)}], "startup_recipe": 1,
                                   "modbus": modbus or {}, "web": {"actions": True, "token": TOKEN, **web}})


def _raw(port: int, request: bytes, source: str = "127.0.0.1") -> bytes:
    """One raw HTTP request (a Host header added after its first line); the answer, b"" when the server closed
    without one."""
    line, rest = request.split(b"\r\n", 1)
    request = line + b"\r\nHost: pinspect\r\n" + rest
    with socket.create_connection(("127.0.0.1", port), timeout=5, source_address=(source, 0)) as s:
        try:
            s.sendall(request)
            out = b""
            while chunk := s.recv(65536):
                out += chunk
            return out
        except ConnectionResetError:
            return b""


def _status(answer: bytes) -> int | None:
    return int(answer.split(b" ", 2)[1]) if answer.startswith(b"HTTP/") else None


def test_request_errors_are_4xx_and_rate_limited_lines_never_tracebacks(tmp_path, log_bytes):
    cfg = _config(tmp_path)
    n = 200

    def attack(port):
        long_name = _raw(port, b"GET /rejects/" + b"a" * 3000 + b".png HTTP/1.1\r\nConnection: close\r\n\r\n")
        long_header = _raw(port, b"GET /api/device HTTP/1.1\r\nX-Junk: " + b"x" * 20000 + b"\r\nConnection: close\r\n\r\n")
        wrong_token = _raw(port, b"POST /api/action/trigger HTTP/1.1\r\nAuthorization: Bearer wrong-token-0123456789\r\n"
                                 b"Content-Length: 0\r\nConnection: close\r\n\r\n")
        return _status(long_name), _status(long_header), _status(wrong_token)

    async def main():
        async with running(cfg, inspector_factory=factory()) as d:
            port = d.web.address[1]
            before = log_bytes.nbytes
            answers = [await asyncio.to_thread(attack, port) for _ in range(n)]
            grown = log_bytes.nbytes - before
            async with aiohttp.ClientSession(headers={"Authorization": f"Bearer {TOKEN}"}) as s:
                async with s.post(f"http://127.0.0.1:{port}/api/action/recipe", data='{"recipe": 1e400}') as r:
                    huge = r.status, await r.text()
                async with s.post(f"http://127.0.0.1:{port}/api/action/recipe", data='{"recipe": NaN}') as r:
                    nan = r.status
            return answers, grown, huge, nan

    answers, grown, huge, nan = asyncio.run(main())
    assert set(answers) == {(404, 400, 401)}, set(answers)
    text = "\n".join(log_bytes.lines)
    assert "Traceback" not in text and grown < 3000, (grown, log_bytes.lines[-5:])
    assert huge[0] == 400 and "recipe" in huge[1] and nan == 400


def test_the_page_honours_the_modbus_allow_lists(tmp_path, log_bytes):
    """Reading from write_allow or read_allow only; actions from write_allow only (and with the token)."""
    nobody = _config(tmp_path / "a")
    reader = _config(tmp_path / "b", {"read_allow": [INTRUDER]})
    trigger = (b"POST /api/action/trigger HTTP/1.1\r\nAuthorization: Bearer " + TOKEN.encode()
               + b"\r\nContent-Length: 0\r\nConnection: close\r\n\r\n")
    device = b"GET /api/device HTTP/1.1\r\nConnection: close\r\n\r\n"
    metrics = b"GET /metrics HTTP/1.1\r\nConnection: close\r\n\r\n"

    async def ask(cfg):
        async with running(cfg, inspector_factory=factory()) as d:
            port = d.web.address[1]
            out = [await asyncio.to_thread(_raw, port, r, INTRUDER) for r in (device, metrics, trigger)]
            own = await asyncio.to_thread(_raw, port, device)
            return [_status(a) for a in out], _status(own), d.cycles

    (n_device, n_metrics, n_trigger), n_own, n_cycles = asyncio.run(ask(nobody))
    (r_device, r_metrics, r_trigger), r_own, r_cycles = asyncio.run(ask(reader))
    assert (n_device, n_metrics, n_trigger) == (None, None, None) and n_own == 200 and n_cycles == 0
    assert (r_device, r_metrics, r_trigger) == (200, 200, 403) and r_own == 200 and r_cycles == 0
    assert any("127.0.0.2" in line and "not in modbus.write_allow or read_allow" in line for line in log_bytes.lines)


def test_idle_page_connections_are_closed(tmp_path):
    cfg = _config(tmp_path, idle_timeout_s=1)

    async def main():
        async with running(cfg, inspector_factory=factory()) as d:
            port = d.web.address[1]
            idle = await asyncio.to_thread(socket.create_connection, ("127.0.0.1", port), 5)
            idle.settimeout(4)
            try:
                closed = await asyncio.to_thread(idle.recv, 1) == b""
            except ConnectionResetError:
                closed = True
            idle.close()
            await wait_until(lambda: not d.web.connections.open)
            return closed

    assert asyncio.run(main())


def test_a_reconnecting_page_flood_at_1024_fds_leaves_the_plcs_cycle_intact(led, tmp_path):
    """Issue 29 case 1: idle connections to the page at prlimit --nofile=1024, from the PLC's own address, by three
    processes that reopen every connection the daemon closes (1,200 held when they can); the real daemon."""
    quiet, flood, attackers = flood_at_fd_limit(led / "led5mm.pinb", led / "set", tmp_path, target="page", source="127.0.0.1")
    assert_plc_unharmed("page flood at 1024 fds", quiet, flood, attackers)
