"""The PLC's cycle during network floods: the real daemon, plc-sim, and attackers on the page and Modbus ports.

One run starts ``pinspect run`` (replay camera, a real LED bundle) under ``prlimit --nofile=N`` for each
descriptor limit, waits for the compiled kernels, measures a quiet window, then one window per flood: idle
connections to the page, a reconnecting Modbus flood (idle connections, reopened as soon as the server closes
them), both at once; each from an allowed source (127.0.0.1, the PLC's own address) and from a host in no list
(127.0.0.9; Linux routes all of 127/8 to lo), all of it in a network namespace of its own where ``unshare -rn``
works (``flood_support``: no flood touches the host's loopback), else on the host's loopback.  The attacker
is another process that keeps ``--connections`` sockets open per port (1,100 at 1024 descriptors, 9,000 at
8192: more than the daemon could hold) and reopens each one the server closes; it runs at ``--flood-nice``
(19 by default: an attacker is another host, and its user-space CPU on this box is the test's artefact, not
the device's load).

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
import json
import logging
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO), str(REPO / "tests")]  # this tree's daemon (flood_support runs the one it imports)
from flood_support import (  # noqa: E402
    IN_NAMESPACE,
    LOG_BYTES_PER_MIN,
    DaemonProcess,
    fingerprint,
    flood_report,
    free_port,
    in_private_network,
    plc_cycles,
    private_network,
    reconnecting_flood,
    window,
)

CACHE = REPO / ".cache" / "bench_floods"
SOURCES = {"allowed": "127.0.0.1", "disallowed": "127.0.0.9"}
CONNECTIONS = {1024: 1100, 8192: 9000}  # per flooded port: beyond the limit, as the floods were
P99_GOAL = 2.0

async def _one_limit(args, config: Path, fds: int, ports: dict) -> list[dict]:
    daemon = DaemonProcess(config, fds)
    rows = []
    try:
        daemon.wait_for_line((b"kernels compiled", b"kernels numpy (failed"), 600)
        await plc_cycles(ports["modbus"], 2.0, args.plc_cycles)  # warm-up: caches, the first connection
        t0 = time.monotonic()
        cycles, failures = await plc_cycles(ports["modbus"], args.window, args.plc_cycles)
        quiet_row = {"fds": fds, "flood": "quiet", "source": "-",
                     **window(daemon, t0, time.monotonic(), cycles, failures, None)}
        quiet = {fingerprint(c) for c in cycles}
        quiet_row["distinct_results"] = len(quiet)
        rows.append(quiet_row)
        print(f"  {fds} fds quiet: {len(cycles)} cycles, p99 {quiet_row['p99_ms']:.1f} ms", file=sys.stderr, flush=True)
        for flood in args.floods:
            targets = {"page": [ports["page"]], "modbus": [ports["modbus"]], "both": [ports["page"], ports["modbus"]]}[flood]
            for source in args.sources:
                n = args.connections or CONNECTIONS.get(fds, fds + 100)
                procs = await reconnecting_flood(targets, n, SOURCES[source], args.window + 1.0, nice=args.flood_nice)
                t0 = time.monotonic()
                cycles, failures = await plc_cycles(ports["modbus"], args.window, args.plc_cycles)
                t1 = time.monotonic()
                attack = await flood_report(procs)
                row = {"fds": fds, "flood": flood, "source": f"{source} ({SOURCES[source]})", "connections": n,
                       "attacker": attack, **window(daemon, t0, t1, cycles, failures, quiet)}
                row["p99_over_quiet"] = row["p99_ms"] / quiet_row["p99_ms"] if row["p99_ms"] else None
                rows.append(row)
                print(f"  {fds} fds {flood} {source}: {row['correct']}/{row['cycles']} correct, {row['failures']} failures, "
                      f"p99 {row['p99_ms'] or 0:.1f} ms, {row['log_bytes_per_min'] / 1000:.1f} kB/min, fds {row['fds_peak']}",
                      file=sys.stderr, flush=True)
                await asyncio.sleep(args.settle)  # the attacker's sockets gone before the next window
        t0 = time.monotonic()
        cycles, failures = await plc_cycles(ports["modbus"], args.window, args.plc_cycles)  # the machine's drift, for the reader
        again = {"fds": fds, "flood": "quiet again", "source": "-", **window(daemon, t0, time.monotonic(), cycles, failures, quiet)}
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
    if row["log_bytes_per_min"] > LOG_BYTES_PER_MIN:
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
    ap.add_argument("--in-namespace", action="store_true", help=argparse.SUPPRESS)  # the run inside unshare -rn
    args = ap.parse_args()
    if not args.in_namespace and private_network():  # the whole run in a network namespace of its own
        argv = [str(Path(__file__).resolve()), *sys.argv[1:], "--in-namespace"]
        code = f"import runpy, sys; sys.argv = {argv!r}; runpy.run_path(sys.argv[0], run_name='__main__')"
        sys.exit(in_private_network([sys.executable, "-c", code]).returncode)
    args.window = args.window or (5.0 if args.quick else 20.0)
    logging.getLogger("pymodbus").setLevel(logging.CRITICAL)  # plc-sim's failures are counted; its frame dumps are noise
    if bool(args.bundle) != bool(args.set):
        ap.error("give --bundle and --set together")
    CACHE.mkdir(parents=True, exist_ok=True)
    bundle, frames = (args.bundle, args.set) if args.bundle else _led()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        ports = {"modbus": free_port(), "page": free_port()}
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
    network = IN_NAMESPACE if args.in_namespace else "the host's loopback"
    print(f"{args.window:.0f} s windows in {network}; plc-sim from 127.0.0.1, a new connection every {args.plc_cycles} cycles; attacker at "
          f"nice {args.flood_nice}; quiet results distinct: {[r['distinct_results'] for r in rows if r['flood'] == 'quiet']}\n")
    print(table(rows))
    sys.exit(1 if any(_missed(r) for r in rows) else 0)


if __name__ == "__main__":
    main()
