"""The PLC's cycle during network floods: the real daemon, plc-sim, and attackers on the page and Modbus ports.

One run starts ``pinspect run`` (replay camera, a real LED bundle) under ``prlimit --nofile=N`` for each
descriptor limit, waits for the compiled kernels, measures a quiet window, then one window per flood: idle
connections to the page, a reconnecting Modbus flood (idle connections, reopened as soon as the server closes
them), both at once; each from an allowed source (127.0.0.1, the PLC's own address) and from a host in no list
(127.0.0.9; Linux routes all of 127/8 to lo).  The attacker is another process that keeps ``--connections``
sockets open per port (1,100 at 1024 descriptors, 9,000 at 8192: more than the daemon could hold) and
reopens each one the server closes; it runs at ``--flood-nice`` (19 by default: an attacker is another
host, and its user-space CPU on this box is the test's artefact, not the device's load).

Per window: plc-sim cycles completed and correct (the same result code and correction as some quiet cycle:
the replay set's frames are deterministic), plc-sim failures (a connection refused or closed, a timeout),
trigger -> RESULT_VALID p50 / p99 and the p99 over the same daemon's quiet p99 (goal <= 2x), the daemon's log
bytes per minute (its stderr, all lines; goal <= 1 MB per flood minute) and its open descriptors at peak
(/proc/PID/fd, sampled every 0.1 s).  plc-sim reconnects every ``--plc-cycles`` cycles, as a PLC that drops
its connection between parts would.  A last quiet window ("quiet again") shows how far the machine itself
drifted over the run.

    python benchmarks/bench_floods.py [--quick] [--window 20] [--fds 1024 8192] [--floods page modbus both]
                                      [--sources allowed disallowed] [--bundle B --set DIR] [--json OUT]

Without ``--bundle`` the LED bundle and a 6-frame set are built once into .cache/bench_floods.  Prints one
markdown table (and writes every figure to ``--json``); exit status 1 if a goal is missed.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import yaml

from service.core.errors import UserError
from service.modbus.client import LinkError
from service.modbus.plc_sim import run_plc_sim

REPO = Path(__file__).resolve().parents[1]
CACHE = REPO / ".cache" / "bench_floods"
SOURCES = {"allowed": "127.0.0.1", "disallowed": "127.0.0.9"}
CONNECTIONS = {1024: 1100, 8192: 9000}  # per flooded port: beyond the limit, as the floods were
P99_GOAL, LOG_GOAL_BYTES_PER_MIN = 2.0, 1_000_000

# keeps n sockets open to the port from source, reopening each one the server closes, for the given seconds
_FLOOD = r"""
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


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _percentile(values, q):
    s = sorted(values)
    return s[min(len(s) - 1, round(q * (len(s) - 1)))]


class _Daemon:
    """``pinspect run`` under ``prlimit --nofile=FDS``; its stderr (the log) and its descriptors recorded with times."""

    def __init__(self, config: Path, fds: int):
        env = {k: v for k, v in os.environ.items() if k not in ("JOURNAL_STREAM", "INVOCATION_ID")}  # the text log
        env["PYTHONPATH"] = str(REPO)
        self.proc = subprocess.Popen(["prlimit", f"--nofile={fds}", sys.executable, "-m", "service.cli", "run",
                                      "--config", str(config)], stderr=subprocess.PIPE, env=env, cwd=REPO)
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
                raise SystemExit(f"the daemon exited with code {self.proc.returncode}:\n{tail}")
            for *_, line in self.lines[seen:]:
                if any(w in line for w in words):
                    return line
            seen = len(self.lines)
            time.sleep(0.2)
        raise SystemExit(f"the daemon did not log any of {words} within {timeout_s:.0f} s")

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


async def _plc(port: int, seconds: float, per_connection: int) -> tuple[list[dict], list[str]]:
    """plc-sim from 127.0.0.1 for ``seconds``, a new connection every ``per_connection`` cycles."""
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


async def _flood(ports: list[int], n: int, source: str, seconds: float, nice: int) -> list:
    """One attacker process per port (see ``_FLOOD``)."""
    return [await asyncio.create_subprocess_exec("nice", "-n", str(nice), sys.executable, "-c", _FLOOD, str(n), str(p),
                                                 source, str(seconds), stdout=asyncio.subprocess.PIPE) for p in ports]


def _fingerprint(c: dict) -> tuple:
    return c["code_name"], round(c["dx_mm"], 3), round(c["dy_mm"], 3), round(c["dtheta_deg"], 3)


def _window(daemon: _Daemon, t0: float, t1: float, cycles: list[dict], failures: list[str], quiet: set | None) -> dict:
    t = [c["trigger_to_valid_ms"] for c in cycles]
    correct = sum(_fingerprint(c) in quiet for c in cycles) if quiet is not None else len(cycles)
    log = daemon.log_between(t0, t1)
    minutes = (t1 - t0) / 60
    return {"cycles": len(cycles), "correct": correct, "failures": len(failures), "failure_examples": failures[:3],
            "p50_ms": statistics.median(t) if t else None, "p99_ms": _percentile(t, 0.99) if t else None,
            "log_bytes_per_min": log["bytes"] / minutes, "other_log_bytes_per_min": log["other_bytes"] / minutes,
            "tracebacks": log["tracebacks"], "log_lines": log["other_lines"], "fds_peak": daemon.fds_between(t0, t1),
            "seconds": t1 - t0}


async def _one_limit(args, config: Path, fds: int, ports: dict) -> list[dict]:
    daemon = _Daemon(config, fds)
    rows = []
    try:
        daemon.wait_for_line((b"kernels compiled", b"kernels numpy (failed"), 600)
        await _plc(ports["modbus"], 2.0, args.plc_cycles)  # warm-up: caches, the first connection
        t0 = time.monotonic()
        cycles, failures = await _plc(ports["modbus"], args.window, args.plc_cycles)
        quiet_row = {"fds": fds, "flood": "quiet", "source": "-",
                     **_window(daemon, t0, time.monotonic(), cycles, failures, None)}
        quiet = {_fingerprint(c) for c in cycles}
        quiet_row["distinct_results"] = len(quiet)
        rows.append(quiet_row)
        print(f"  {fds} fds quiet: {len(cycles)} cycles, p99 {quiet_row['p99_ms']:.1f} ms", file=sys.stderr, flush=True)
        for flood in args.floods:
            targets = {"page": [ports["page"]], "modbus": [ports["modbus"]], "both": [ports["page"], ports["modbus"]]}[flood]
            for source in args.sources:
                n = args.connections or CONNECTIONS.get(fds, fds + 100)
                procs = await _flood(targets, n, SOURCES[source], args.window + 1.0, args.flood_nice)
                t0 = time.monotonic()
                cycles, failures = await _plc(ports["modbus"], args.window, args.plc_cycles)
                t1 = time.monotonic()
                attack = [json.loads((await p.communicate())[0] or b"{}") for p in procs]
                row = {"fds": fds, "flood": flood, "source": f"{source} ({SOURCES[source]})", "connections": n,
                       "attacker": attack, **_window(daemon, t0, t1, cycles, failures, quiet)}
                row["p99_over_quiet"] = row["p99_ms"] / quiet_row["p99_ms"] if row["p99_ms"] else None
                rows.append(row)
                print(f"  {fds} fds {flood} {source}: {row['correct']}/{row['cycles']} correct, {row['failures']} failures, "
                      f"p99 {row['p99_ms'] or 0:.1f} ms, {row['log_bytes_per_min'] / 1000:.1f} kB/min, fds {row['fds_peak']}",
                      file=sys.stderr, flush=True)
                await asyncio.sleep(args.settle)  # the attacker's sockets gone before the next window
        t0 = time.monotonic()
        cycles, failures = await _plc(ports["modbus"], args.window, args.plc_cycles)  # the machine's drift, for the reader
        again = {"fds": fds, "flood": "quiet again", "source": "-", **_window(daemon, t0, time.monotonic(), cycles, failures, quiet)}
        again["p99_over_quiet"] = again["p99_ms"] / quiet_row["p99_ms"] if again["p99_ms"] else None
        rows.append(again)
    finally:
        daemon.stop()
    return rows


def _missed(row: dict) -> list[str]:
    if row["flood"].startswith("quiet"):
        return []
    miss = []
    if row["failures"] or row["correct"] < row["cycles"] or not row["cycles"]:
        miss.append("cycles")
    if row["p99_over_quiet"] is None or row["p99_over_quiet"] > P99_GOAL:
        miss.append("p99")
    if row["log_bytes_per_min"] > LOG_GOAL_BYTES_PER_MIN:
        miss.append("log")
    return miss


def table(rows: list[dict]) -> str:
    out = ["| fds | flood | source | cycles correct / done | plc-sim failures | p50 / p99 (ms) | p99 / quiet | "
           "log kB/min (not cycle lines) | daemon fds peak | attacker opened | goals |",
           "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        ratio = f"{r['p99_over_quiet']:.2f}x" if r.get("p99_over_quiet") else "-"
        times = f"{r['p50_ms']:.1f} / {r['p99_ms']:.1f}" if r["p99_ms"] else "-"
        opened = sum(a.get("opened", 0) for a in r.get("attacker", [])) if "attacker" in r else "-"
        miss = _missed(r)
        goals = "-" if r["flood"].startswith("quiet") else ("met" if not miss else "missed: " + ", ".join(miss))
        out.append(f"| {r['fds']} | {r['flood']} | {r['source']} | {r['correct']} / {r['cycles']} | {r['failures']} | {times} | "
                   f"{ratio} | {r['log_bytes_per_min'] / 1000:.1f} ({r['other_log_bytes_per_min'] / 1000:.1f}) | "
                   f"{r['fds_peak']} | {opened} | {goals} |")
    return "\n".join(out)


def _led() -> tuple[Path, Path]:
    """The LED bundle and a 6-frame set, built once into .cache/bench_floods."""
    bundle, frames = CACHE / "led5mm.pinb", CACHE / "set"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    if not bundle.exists():
        subprocess.run([sys.executable, "-m", "setup_tools.cli", "build", "led5mm", "-o", str(bundle)], check=True, env=env,
                       stdout=subprocess.DEVNULL)
    if not frames.exists():
        subprocess.run([sys.executable, "-m", "setup_tools.cli", "simulate", "led5mm", "--frames", "6", "--out", str(frames),
                        "--seed", "3", "--noise", "2", "--blur", "0.7"], check=True, env=env, stdout=subprocess.DEVNULL)
    return bundle, frames


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="5 s windows (about 2 minutes in all)")
    ap.add_argument("--window", type=float, help="seconds per window (default 20; --quick 5)")
    ap.add_argument("--settle", type=float, default=2.0, help="seconds after each flood before the next window")
    ap.add_argument("--fds", type=int, nargs="+", default=[1024, 8192], help="the daemon's prlimit --nofile values")
    ap.add_argument("--floods", nargs="+", choices=("page", "modbus", "both"), default=["page", "modbus", "both"])
    ap.add_argument("--sources", nargs="+", choices=tuple(SOURCES), default=list(SOURCES))
    ap.add_argument("--connections", type=int, help="sockets the attacker keeps open per port (default 1,100 at 1024 fds, "
                    "9,000 at 8192, the limit + 100 otherwise)")
    ap.add_argument("--plc-cycles", type=int, default=10, help="plc-sim cycles per connection (default 10)")
    ap.add_argument("--flood-nice", type=int, default=19, help="the attacker's nice value (default 19)")
    ap.add_argument("--bundle", type=Path, help="a part bundle (default: the LED, built into .cache/bench_floods)")
    ap.add_argument("--set", type=Path, help="its replay set (frame_NNNN.png)")
    ap.add_argument("--json", type=Path, default=CACHE / "floods.json", help="every figure (default %(default)s)")
    args = ap.parse_args()
    args.window = args.window or (5.0 if args.quick else 20.0)
    logging.getLogger("pymodbus").setLevel(logging.CRITICAL)  # plc-sim's failures are counted; its frame dumps are noise
    if bool(args.bundle) != bool(args.set):
        ap.error("give --bundle and --set together")
    CACHE.mkdir(parents=True, exist_ok=True)
    bundle, frames = (args.bundle, args.set) if args.bundle else _led()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        ports = {"modbus": _free_port(), "page": _free_port()}
        config = Path(tmp) / "pinspect.yaml"
        config.write_text(yaml.safe_dump({
            "modbus": {"host": "127.0.0.1", "port": ports["modbus"]},
            "web": {"port": ports["page"]},
            "camera": {"source": "replay", "path": str(frames.resolve())},
            "recipes": [{"number": 1, "bundle": str(bundle.resolve())}],
            "startup_recipe": 1,
            "state": {"dir": str(Path(tmp) / "state")},
            "bundles": {"allow_unsigned": True},
        }))
        for fds in args.fds:
            rows += asyncio.run(_one_limit(args, config, fds, ports))
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(rows, indent=1))
    print(f"{args.window:.0f} s windows; plc-sim from 127.0.0.1, a new connection every {args.plc_cycles} cycles; attacker at "
          f"nice {args.flood_nice}; quiet results distinct: {[r['distinct_results'] for r in rows if r['flood'] == 'quiet']}\n")
    print(table(rows))
    sys.exit(1 if any(_missed(r) for r in rows) else 0)


if __name__ == "__main__":
    main()
