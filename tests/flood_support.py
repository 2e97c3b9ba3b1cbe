"""Shared by the flood tests (Modbus and the page) and ``benchmarks/bench_floods.py``: idle connections from a
child process, the reconnecting attacker (several processes), the real daemon under ``prlimit``, plc-sim
reconnecting as a PLC does, the log's size, the file descriptor limit, and a private network namespace for them.

The floods of the real daemon (``flood_at_fd_limit``, the benchmark) run in a network namespace of their own
(``unshare -rn``: a user and a network namespace, no privilege needed, its own loopback) where the machine
allows one: the daemon still binds 127.0.0.1, the sources in no list are other 127.0.0.x there, and no flood
touches the host's loopback or its ports.  Where it does not (a CI box without user namespaces) they run on the
host's loopback, as before, never skipped; the figures say which (``network``)."""

import asyncio
import contextlib
import functools
import json
import logging
import os
import resource
import signal
import socket
import statistics
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import yaml
from daemon_support import free_port

import service
from service.core.errors import UserError
from service.modbus.client import LinkError
from service.modbus.plc_sim import run_plc_sim

CODE = Path(service.__file__).resolve().parents[1]  # the tree whose daemon runs: a baseline's under its PYTHONPATH
LOG_BYTES_PER_MIN = 1_000_000  # the goal: log growth per flood minute
# the descriptors the start-up check counts with the defaults: Modbus 16 + 256 new ones in their grace + the page 32
# + two backlogs of 64 + 256 for the camera, state files and logging (a number, not imported: the flood tests also
# run against old code)
FD_BUDGET = 688


class LogBytes(logging.Handler):
    """Counts what the daemon would write to its log (its own text format), all loggers."""

    def __init__(self):
        super().__init__(logging.DEBUG)
        self.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        self.lines: list[str] = []

    def emit(self, record):
        self.lines.append(self.format(record))

    @property
    def nbytes(self) -> int:
        return sum(len(line) + 1 for line in self.lines)



def raise_fd_limit(need: int) -> None:
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft != resource.RLIM_INFINITY and soft < need:
        if hard != resource.RLIM_INFINITY and hard < need:
            pytest.skip(f"needs {need} file descriptors, the hard limit is {hard}")
        resource.setrlimit(resource.RLIMIT_NOFILE, (need, hard))


# another process, as an attacker is: a flood thread in the daemon's process would fight it for the GIL
_FLOOD = """
import resource, socket, sys
n, port, source = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
hard = resource.getrlimit(resource.RLIMIT_NOFILE)[1]
resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))  # the daemon's limit (inherited) is not the attacker's
socks = [socket.create_connection(("127.0.0.1", port), timeout=10, source_address=(source, 0)) for _ in range(n)]
print("connected", flush=True)
sys.stdin.readline()
closed = 0
for s in socks:
    s.settimeout(0.02)
    try:
        closed += s.recv(1) == b""
    except ConnectionResetError:
        closed += 1
    except socket.timeout:
        pass
print(closed, flush=True)
"""


class Flood:
    """``n`` idle connections from ``source``, opened by a child process; ``await closed()`` counts the server's closes."""

    def __init__(self, port: int, n: int, source: str):
        self.args = (str(n), str(port), source)

    async def start(self) -> None:
        self.proc = await asyncio.create_subprocess_exec(sys.executable, "-c", _FLOOD, *self.args,
                                                         stdin=asyncio.subprocess.PIPE, stdout=asyncio.subprocess.PIPE)
        self.connected = asyncio.create_task(self.proc.stdout.readline())

    async def closed(self) -> int:
        assert await self.connected == b"connected\n"
        self.proc.stdin.write(b"\n")
        closed = int(await self.proc.stdout.readline())
        await self.proc.wait()
        return closed




# keeps n sockets open to the port from source, reopening each one the server closes, for the given seconds
_RECONNECTING = r"""
import json, resource, selectors, socket, sys, time
n, port, source, seconds = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3], float(sys.argv[4])
hard = resource.getrlimit(resource.RLIMIT_NOFILE)[1]
resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))  # the daemon's limit is not the attacker's
no_port = getattr(socket, "IP_BIND_ADDRESS_NO_PORT", 24)  # the port chosen at connect: 4-tuples, not ports, run out
sel, held, peak, opened, closed, failed = selectors.DefaultSelector(), 0, 0, 0, 0, 0
end = time.monotonic() + seconds
while time.monotonic() < end:
    while held < n and time.monotonic() < end:
        s = socket.socket()
        s.setsockopt(socket.SOL_IP, no_port, 1)
        s.settimeout(0.5)
        try:
            s.bind((source, 0))
            s.connect(("127.0.0.1", port))
        except OSError:
            s.close()
            failed += 1
            break
        s.setblocking(False)
        sel.register(s, selectors.EVENT_READ)
        held, opened = held + 1, opened + 1
    peak = max(peak, held)
    for key, _ in sel.select(timeout=0.01 if held < n else 0.2):
        try:
            if key.fileobj.recv(4096):
                continue
        except BlockingIOError:
            continue
        except OSError:
            pass
        sel.unregister(key.fileobj)
        key.fileobj.close()
        held, closed = held - 1, closed + 1
print(json.dumps({"opened": opened, "closed_by_server": closed, "connect_failures": failed, "held_at_most": peak}))
"""


async def reconnecting_flood(ports: list[int], n: int, source: str, seconds: float, *, nice: int = 19,
                             processes: int = 1) -> list:
    """``processes`` attackers per port, each keeping ``n`` idle sockets open from ``source`` for ``seconds`` and
    reopening each one the server closes (the issue's flood: one process that opens once is closed faster than it
    fills a table).  ``await flood_report(procs)`` collects what each one did."""
    return [await asyncio.create_subprocess_exec("nice", "-n", str(nice), sys.executable, "-c", _RECONNECTING, str(n), str(p),
                                                 source, str(seconds), stdout=asyncio.subprocess.PIPE)
            for p in ports for _ in range(processes)]


async def flood_report(procs: list) -> list[dict]:
    return [json.loads((await p.communicate())[0] or b"{}") for p in procs]


class DaemonProcess:
    """``pinspect run`` under ``prlimit --nofile=FDS``; its stderr (the log) and its descriptors recorded with times."""

    def __init__(self, config: Path, fds: int):
        env = {k: v for k, v in os.environ.items() if k not in ("JOURNAL_STREAM", "INVOCATION_ID")}  # the text log
        env["PYTHONPATH"] = str(CODE)
        self.proc = subprocess.Popen(["prlimit", f"--nofile={fds}", sys.executable, "-m", "service.cli", "run",
                                      "--config", str(config)], stderr=subprocess.PIPE, env=env, cwd=CODE)
        self.lines: list[tuple[float, int, bool, bytes]] = []  # (monotonic s, bytes, a cycle line, the text)
        self.fds: list[tuple[float, int]] = []
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=f, daemon=True) for f in (self._read_log, self._sample_fds)]
        for t in self._threads:
            t.start()

    def _read_log(self) -> None:
        for line in self.proc.stderr:
            self.lines.append((time.monotonic(), len(line), b" pinspect.cycle: " in line, line))

    def _sample_fds(self) -> None:
        while not self._stop.wait(0.1):
            with contextlib.suppress(OSError):
                self.fds.append((time.monotonic(), len(os.listdir(f"/proc/{self.proc.pid}/fd"))))

    def wait_for_line(self, words: tuple[bytes, ...], timeout_s: float) -> bytes:
        deadline = time.monotonic() + timeout_s
        seen = 0
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                tail = b"".join(line for *_, line in self.lines[-5:]).decode(errors="replace")
                raise RuntimeError(f"the daemon exited with code {self.proc.returncode}:\n{tail}")
            for *_, line in self.lines[seen:]:
                if any(w in line for w in words):
                    return line
            seen = len(self.lines)
            time.sleep(0.2)
        raise RuntimeError(f"the daemon did not log any of {words} within {timeout_s:.0f} s")

    def log_between(self, t0: float, t1: float) -> dict:
        inside = [(n, cycle, text) for t, n, cycle, text in self.lines if t0 <= t < t1]
        other = [text.decode(errors="replace").rstrip() for n, cycle, text in inside if not cycle]
        return {"bytes": sum(n for n, _, _ in inside), "other_bytes": sum(n for n, cycle, _ in inside if not cycle),
                "tracebacks": sum("Traceback" in line for line in other), "other_lines": other[:8]}

    def fds_between(self, t0: float, t1: float) -> int:
        return max((n for t, n in self.fds if t0 <= t <= t1), default=-1)

    def stop(self) -> None:
        self._stop.set()
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(15)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self._threads[0].join(5)
        self.proc.stderr.close()


async def plc_cycles(port: int, seconds: float, per_connection: int) -> tuple[list[dict], list[str]]:
    """plc-sim from 127.0.0.1 for ``seconds``, a new connection every ``per_connection`` cycles (a PLC that drops
    its connection between parts): the cycles done and the failures (a connection refused or closed, a timeout)."""
    cycles, failures = [], []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        try:
            out = await run_plc_sim("127.0.0.1", port, cycles=per_connection, timeout_s=5.0)
        except (UserError, LinkError, OSError) as e:  # the connection itself refused or dropped
            out = {"ok": False, "error": str(e), "cycles": []}
        cycles += out["cycles"]
        if not out["ok"]:
            failures.append(out.get("error") or "failed")
            await asyncio.sleep(0.1)
    return cycles, failures


async def slow_first_requests(port: int, seconds: float, scan_s: float) -> tuple[int, list[str]]:
    """A PLC whose program sends its first request one scan (``scan_s``) after its connection opens, reconnecting
    for every request from 127.0.0.1 for ``seconds``: the reconnects and the requests lost (closed or unanswered)."""
    request = struct.pack(">HHHBBHH", 1, 0, 6, 1, 3, 100, 1)  # read STATUS, unit 1
    done, lost = 0, []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        done += 1
        try:
            reader, writer = await asyncio.wait_for(asyncio.open_connection("127.0.0.1", port), 5.0)
        except (OSError, asyncio.TimeoutError) as e:
            lost.append(f"connect: {e!r}")
            continue
        try:
            await asyncio.sleep(scan_s)
            writer.write(request)
            reply = await asyncio.wait_for(reader.readexactly(11), 2.0)
            if reply[7] != 3:
                lost.append(f"answer {reply.hex()}")
        except (OSError, asyncio.IncompleteReadError, asyncio.TimeoutError) as e:
            lost.append(f"{type(e).__name__}")
        finally:
            writer.close()
    return done, lost


def fingerprint(c: dict) -> tuple:
    """What must not change under a flood: the result code and the correction (the replay set is deterministic)."""
    return c["code_name"], round(c["dx_mm"], 3), round(c["dy_mm"], 3), round(c["dtheta_deg"], 3)


def percentile(values, q):
    s = sorted(values)
    return s[min(len(s) - 1, round(q * (len(s) - 1)))]


def window(daemon: DaemonProcess, t0: float, t1: float, cycles: list[dict], failures: list[str], quiet: set | None) -> dict:
    """One window's figures: cycles done and correct (their fingerprint among the quiet ones), plc-sim failures,
    trigger -> RESULT_VALID p50 / p99, the daemon's log bytes per minute and its descriptors at peak."""
    t = [c["trigger_to_valid_ms"] for c in cycles]
    correct = sum(fingerprint(c) in quiet for c in cycles) if quiet is not None else len(cycles)
    log = daemon.log_between(t0, t1)
    minutes = (t1 - t0) / 60
    return {"cycles": len(cycles), "correct": correct, "failures": len(failures), "failure_examples": failures[:3],
            "p50_ms": statistics.median(t) if t else None, "p99_ms": percentile(t, 0.99) if t else None,
            "log_bytes_per_min": log["bytes"] / minutes, "other_log_bytes_per_min": log["other_bytes"] / minutes,
            "tracebacks": log["tracebacks"], "log_lines": log["other_lines"], "fds_peak": daemon.fds_between(t0, t1),
            "seconds": t1 - t0}


SIOCSIFFLAGS, IFF_UP_LOOPBACK_RUNNING = 0x8914, 0x1 | 0x8 | 0x40  # <linux/sockios.h>, <net/if.h>
IN_NAMESPACE = "private network namespace"


@functools.cache
def private_network() -> bool:
    """``unshare -rn`` works here (user namespaces allowed, util-linux present)."""
    try:
        return subprocess.run(["unshare", "-rn", "true"], capture_output=True, timeout=10).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


def loopback_up() -> None:
    """``lo`` up in the namespace this process has just entered (a new one starts with it down)."""
    import fcntl

    with socket.socket() as s:
        fcntl.ioctl(s, SIOCSIFFLAGS, struct.pack("16sH22x", b"lo", IFF_UP_LOOPBACK_RUNNING))


def in_private_network(argv: list[str], **kwargs) -> subprocess.CompletedProcess:
    """Run ``argv`` (a Python command line) in a network namespace of its own with its loopback up; the
    import path of this process goes with it."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in sys.path if p)}
    up = f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); import flood_support; flood_support.loopback_up()"
    assert argv[0] == sys.executable and argv[1] == "-c", argv
    return subprocess.run(["unshare", "-rn", sys.executable, "-c", f"{up}\n{argv[2]}", *argv[3:]], env=env, **kwargs)


_SCENARIO = """
import json, sys
from flood_support import _flood_at_fd_limit
print("RESULT " + json.dumps(_flood_at_fd_limit(**json.loads(sys.argv[1]))), flush=True)
"""


def flood_at_fd_limit(bundle: Path, frames: Path, tmp_path: Path, **kwargs) -> tuple[dict, dict, list[dict]]:
    """``_flood_at_fd_limit`` in a private network namespace (``private_network``), else on the host's loopback;
    the flood window's ``network`` says which."""
    if not private_network():
        quiet, flood, attackers = _flood_at_fd_limit(bundle, frames, tmp_path, **kwargs)
        return quiet, {**flood, "network": "host loopback"}, attackers
    args = json.dumps({"bundle": str(bundle), "frames": str(frames), "tmp_path": str(tmp_path), **kwargs})
    out = in_private_network([sys.executable, "-c", _SCENARIO, args], capture_output=True, text=True, timeout=900)
    results = [line for line in out.stdout.splitlines() if line.startswith("RESULT ")]
    assert out.returncode == 0 and results, out.stderr[-3000:]
    quiet, flood, attackers = json.loads(results[-1][7:])
    return quiet, {**flood, "network": IN_NAMESPACE}, attackers


def _flood_at_fd_limit(bundle: Path, frames: Path, tmp_path: Path, *, target: str, source: str, fds: int = 1024,
                      processes: int = 3, n: int = 400, seconds: float = 8.0, per_connection: int = 5,
                      scan_s: float | None = None) -> tuple[dict, dict, list[dict]]:
    """The real daemon (``bundle`` and the replay set ``frames``) under ``prlimit --nofile=FDS``: a quiet
    window of plc-sim cycles, then ``processes`` reconnecting attackers of ``n`` sockets each on the ``target``
    port ("page" or "modbus") from ``source`` while plc-sim cycles on, reconnecting every ``per_connection``
    cycles (and, with ``scan_s``, ``slow_first_requests`` beside it: the flood window's ``slow_reconnects`` and
    ``slow_lost``).  (quiet window, flood window, the attackers' reports); see ``window``."""
    bundle, frames, tmp_path = Path(bundle), Path(frames), Path(tmp_path)
    ports = {"modbus": free_port(), "page": free_port()}
    config = tmp_path / "pinspect.yaml"
    config.write_text(yaml.safe_dump({
        "modbus": {"host": "127.0.0.1", "port": ports["modbus"]}, "web": {"port": ports["page"]},
        "camera": {"source": "replay", "path": str(frames)}, "recipes": [{"number": 1, "bundle": str(bundle)}],
        "startup_recipe": 1, "state": {"dir": str(tmp_path / "state")}, "bundles": {"allow_unsigned": True}}))
    daemon = DaemonProcess(config, fds)

    async def main():
        daemon.wait_for_line((b"kernels compiled", b"kernels numpy (failed", b"kernels numpy (unavailable"), 300)
        await plc_cycles(ports["modbus"], 1.0, per_connection)  # warm-up: caches, the first connection
        t0 = time.monotonic()
        cycles, failures = await plc_cycles(ports["modbus"], 3.0, per_connection)
        quiet = window(daemon, t0, time.monotonic(), cycles, failures, None)
        expected = {fingerprint(c) for c in cycles}
        procs = await reconnecting_flood([ports[target]], n, source, seconds + 1.0, processes=processes)
        t0 = time.monotonic()
        slow = asyncio.create_task(slow_first_requests(ports["modbus"], seconds, scan_s)) if scan_s else None
        cycles, failures = await plc_cycles(ports["modbus"], seconds, per_connection)
        flood = window(daemon, t0, time.monotonic(), cycles, failures, expected)
        if slow is not None:
            flood["slow_reconnects"], lost = await slow
            flood["slow_lost"], flood["slow_lost_examples"] = len(lost), lost[:3]
        return quiet, flood, await flood_report(procs)

    try:
        return asyncio.run(main())
    finally:
        daemon.stop()


def assert_plc_unharmed(name: str, quiet: dict, flood: dict, attackers: list[dict], *, failures_allowed: float = 0.0) -> None:
    """The issue's goals for one flood window (``flood_at_fd_limit``): every cycle done and correct, no plc-sim
    failure (``failures_allowed``: a share of the cycles, where a measured gap is held to what was measured), the
    daemon's descriptors within its budget, no traceback, the log within its growth; and the flood was one (the
    attackers reopened what was closed)."""
    print(f"\n{name}: quiet {quiet['cycles']} cycles p99 {quiet['p99_ms']:.1f} ms; flood {flood}; {attackers}")
    assert quiet["cycles"] >= 6 and flood["cycles"] >= 10 and flood["correct"] == flood["cycles"], flood
    assert flood["failures"] <= failures_allowed * flood["cycles"] and not flood.get("slow_lost"), flood
    assert 0 < flood["fds_peak"] <= FD_BUDGET and flood["tracebacks"] == 0, flood
    assert flood["other_log_bytes_per_min"] <= LOG_BYTES_PER_MIN, flood["log_lines"]
    assert sum(a["opened"] for a in attackers) >= 1200
