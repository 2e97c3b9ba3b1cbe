"""A real headless browser for the page tests: Debian's chromium, driven over the DevTools protocol.

``async with Browser(tmp_path) as b``: starts ``chromium --headless`` with a DevTools port on
127.0.0.1, attaches to its page over a WebSocket (aiohttp's client), and offers ``goto``,
``evaluate`` (a JS expression's value), ``wait_for`` (a JS condition) and ``screenshot``.
Chromium missing is a failure that says how to install it, never a skip: ``make test`` installs
it when run as root.
"""

from __future__ import annotations

import asyncio
import base64
import itertools
import json
import re
import shutil
import time
from pathlib import Path

import aiohttp

INSTALL = "chromium is not installed: apt-get install -y chromium (make test's set-up installs it when run as root)"


def chromium() -> str:
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        raise AssertionError(INSTALL)
    return exe


class Browser:
    def __init__(self, profile: Path, *, width: int = 1400, height: int = 1700):
        self.profile, self.size = profile, (width, height)
        self._ids = itertools.count(1)

    async def __aenter__(self) -> "Browser":
        self.proc = await asyncio.create_subprocess_exec(
            chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--no-first-run",
            "--remote-debugging-address=127.0.0.1", "--remote-debugging-port=0", f"--user-data-dir={self.profile}",
            f"--window-size={self.size[0]},{self.size[1]}", "--hide-scrollbars", "about:blank",
            stdout=asyncio.subprocess.DEVNULL, stderr=asyncio.subprocess.PIPE)
        port = await asyncio.wait_for(self._devtools_port(), 60)
        self.http = aiohttp.ClientSession()
        async with self.http.get(f"http://127.0.0.1:{port}/json/list") as r:
            page = next(t for t in await r.json() if t["type"] == "page")
        self.ws = await self.http.ws_connect(page["webSocketDebuggerUrl"], max_msg_size=0)
        await self.send("Page.enable")
        await self.send("Runtime.enable")
        return self

    async def _devtools_port(self) -> int:
        while True:
            line = (await self.proc.stderr.readline()).decode(errors="replace")
            if not line:
                raise AssertionError(f"chromium exited before its DevTools port opened (rc {await self.proc.wait()})")
            m = re.search(r"DevTools listening on ws://127\.0\.0\.1:(\d+)/", line)
            if m:
                asyncio.get_running_loop().create_task(self._drain())
                return int(m.group(1))

    async def _drain(self) -> None:
        while await self.proc.stderr.readline():
            pass

    async def __aexit__(self, *exc) -> None:
        await self.ws.close()
        await self.http.close()
        self.proc.terminate()
        try:
            await asyncio.wait_for(self.proc.wait(), 10)
        except asyncio.TimeoutError:
            self.proc.kill()
            await self.proc.wait()

    async def send(self, method: str, **params) -> dict:
        """One DevTools command; its result (events in between are dropped)."""
        n = next(self._ids)
        await self.ws.send_json({"id": n, "method": method, "params": params})
        while True:
            msg = json.loads((await self.ws.receive(timeout=60)).data)
            if msg.get("id") == n:
                if "error" in msg:
                    raise AssertionError(f"{method}: {msg['error']}")
                return msg["result"]

    async def goto(self, url: str) -> None:
        await self.send("Page.navigate", url=url)

    async def evaluate(self, expression: str):
        r = await self.send("Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=True)
        if "exceptionDetails" in r:
            raise AssertionError(f"{expression}: {r['exceptionDetails']}")
        return r["result"].get("value")

    async def wait_for(self, condition: str, timeout_s: float = 20.0, interval_s: float = 0.02) -> float:
        """Poll a JS condition until true; seconds it took.  AssertionError after ``timeout_s``."""
        t0 = time.monotonic()
        while not await self.evaluate(f"(() => {{ try {{ return Boolean({condition}); }} catch (e) {{ return false; }} }})()"):
            if time.monotonic() - t0 > timeout_s:
                raise AssertionError(f"the page never showed: {condition}")
            await asyncio.sleep(interval_s)
        return time.monotonic() - t0

    async def screenshot(self, path: Path) -> Path:
        r = await self.send("Page.captureScreenshot", format="png", captureBeyondViewport=False)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(base64.b64decode(r["data"]))
        return path
