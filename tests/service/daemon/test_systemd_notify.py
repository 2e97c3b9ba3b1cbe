"""systemd's notify protocol for real: a unix datagram socket stands in for systemd's NOTIFY_SOCKET.

The last test runs ``pinspect run`` as a subprocess under that socket with a
watchdog, and stops it with SIGTERM as systemd would.
"""

import asyncio
import os
import signal
import socket
import subprocess
import sys
import time

import pytest
from daemon_support import factory, running, write_config

from service.daemon.systemd_notify import Notifier


@pytest.fixture
def notify_socket(tmp_path):
    path = str(tmp_path / "notify.sock")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(path)
    s.settimeout(5)
    yield path, s
    s.close()


def _messages(sock, until: str, timeout_s: float = 10.0) -> list[dict]:
    """Datagrams as dicts until one holds the line ``until``."""
    out, deadline = [], time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        sock.settimeout(max(0.01, deadline - time.monotonic()))
        try:
            data = sock.recv(4096).decode()
        except socket.timeout:
            break
        out.append(dict(line.split("=", 1) for line in data.splitlines()))
        if until in data.splitlines():
            return out
    raise AssertionError(f"no {until!r} in {out}")


def test_own_datagram_path(notify_socket):
    path, sock = notify_socket
    n = Notifier({"NOTIFY_SOCKET": path}, use_library=False)
    assert not n.uses_library
    assert n.ready("serving") and n.watchdog()
    assert sock.recv(100) == b"READY=1\nSTATUS=serving"
    assert sock.recv(100) == b"WATCHDOG=1"


def test_library_path_sends_the_same_bytes(notify_socket, monkeypatch):
    pytest.importorskip("systemd.daemon")
    path, sock = notify_socket
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    n = Notifier()
    assert n.uses_library and n.stopping("bye")
    assert sock.recv(100) == b"STOPPING=1\nSTATUS=bye"


def test_abstract_socket_and_no_socket(tmp_path):
    name = f"pinspect-test-{os.getpid()}"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind("\0" + name)
    s.settimeout(2)
    try:
        assert Notifier({"NOTIFY_SOCKET": "@" + name}, use_library=False).status("x")
        assert s.recv(100) == b"STATUS=x"
    finally:
        s.close()
    quiet = Notifier({}, use_library=False)
    assert not quiet.enabled and not quiet.ready("nobody listens")


def test_unreachable_socket_is_not_fatal(tmp_path):
    n = Notifier({"NOTIFY_SOCKET": str(tmp_path / "gone.sock")}, use_library=False)
    assert n.ready("x") is False and n.watchdog() is False


@pytest.mark.parametrize(
    "env, interval",
    [
        ({"WATCHDOG_USEC": "4000000"}, 2.0),
        ({"WATCHDOG_USEC": "4000000", "WATCHDOG_PID": str(os.getpid())}, 2.0),
        ({"WATCHDOG_USEC": "4000000", "WATCHDOG_PID": "1"}, None),  # meant for another process
        ({"WATCHDOG_USEC": "0"}, None),
        ({"WATCHDOG_USEC": "soon"}, None),
        ({}, None),
    ],
)
def test_watchdog_interval_is_half_of_watchdog_usec(env, interval):
    assert Notifier(env, use_library=False).watchdog_interval_s == interval


def test_watchdog_pings_only_while_the_command_loop_lives(tmp_path, notify_socket):
    path, sock = notify_socket
    cfg = write_config(tmp_path)
    notifier = Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "40000"}, use_library=False)

    async def main():
        async with running(cfg, inspector_factory=factory(), notifier=notifier) as d:
            await asyncio.sleep(0.2)
            healthy = d.healthy()
            d._tasks[0].cancel()  # the command loop dies: the daemon can no longer answer triggers
            await asyncio.sleep(0.05)
            sock.settimeout(0.01)
            while True:  # drain what was sent while healthy
                try:
                    sock.recv(100)
                except socket.timeout:
                    break
            await asyncio.sleep(0.2)
            pings = 0
            while True:
                try:
                    pings += sock.recv(100) == b"WATCHDOG=1"
                except socket.timeout:
                    break
            return healthy, d.healthy(), pings

    sock.settimeout(0.01)
    healthy, later, pings_after = asyncio.run(main())
    assert healthy and not later and pings_after == 0


@pytest.mark.wallclock
def test_pinspect_run_notifies_and_stops_on_sigterm_within_2_s(tmp_path, notify_socket):
    path, sock = notify_socket
    cfg = write_config(tmp_path)
    env = {**os.environ, "NOTIFY_SOCKET": path, "WATCHDOG_USEC": "200000"}
    env.pop("JOURNAL_STREAM", None)
    env.pop("INVOCATION_ID", None)
    proc = subprocess.Popen(
        [sys.executable, "-m", "service.cli", "run", "--config", cfg["source"]],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        started = _messages(sock, "READY=1", timeout_s=20)
        ready = started[-1]
        assert ready["STATUS"].startswith("modbus 127.0.0.1:") and "no recipe" in ready["STATUS"]
        watchdogs = _messages(sock, "WATCHDOG=1", timeout_s=2)
        assert watchdogs[-1] == {"WATCHDOG": "1"}
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        stopping = _messages(sock, "STOPPING=1", timeout_s=2)
        rc = proc.wait(timeout=2)
        stop_s = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        out, err = proc.communicate()
    assert rc == 0, err
    assert stop_s < 2.0
    assert stopping[-1]["STOPPING"] == "1"
    assert "started: modbus 127.0.0.1:" in err and "stopped in" in err
