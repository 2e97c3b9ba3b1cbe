"""Shared by the flood tests (Modbus and the page): idle connections from a child process, the log's size,
the file descriptor limit."""

import asyncio
import contextlib
import logging
import resource
import sys

import pytest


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


@contextlib.contextmanager
def fd_limit(soft: int):
    """This process (the daemon under test) at ``soft`` file descriptors, as ``prlimit --nofile=SOFT`` would start it."""
    old = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (soft, old[1]))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_NOFILE, old)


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


