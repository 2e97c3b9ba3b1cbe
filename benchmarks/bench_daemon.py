"""Daemon handshake speed and soak: N trigger cycles over Modbus TCP on loopback, memory watched.

Goals (issue 7): handshake overhead (trigger -> RESULT_VALID minus the device's
own cycle time) <= 5 ms p99 on loopback; >= 10 cycles/s sustained with the
replay camera and the LED bundle; memory flat over >= 2,000 cycles.

The daemon runs in a child process (fork) with a replay camera; the PLC side
is ``service.modbus.plc_sim`` in this process.  Without ``--bundle`` the inspection
is a constant-time stand-in (measures the daemon, not the matcher); with
``--bundle B --set DIR`` it is the real ``service.vision.pipeline.Inspector``.

``--page`` (issue 17): the same daemon with a page viewer in a third process that does what the
page's JS does (the long poll on /api/results, the overlay of each new result, the live view at
2 Hz, the registers every second, recipes and rejects every 3 s), switched on and off in
alternate blocks of cycles, so that the loaded machine's drift falls on both alike.  Reports
trigger -> RESULT_VALID (median, p99) with and without the viewer, and the page's latency: from
RESULT_VALID (seen by the PLC's 2 ms poll) to the viewer holding that result's JSON and overlay
(the browser's own drawing not included).

Usage: python benchmarks/bench_daemon.py [--cycles 2000] [--bundle led5mm.pinb --set sets/led] [--page]
Prints one JSON object.

       python benchmarks/bench_daemon.py --parts led5mm ... [--from .cache/bench_matching] [--baseline REV]
                                         [--cycles 200] [--runs 2] [--cpus 0 0,1]
runs the above per part on the bundle and noisy set a ``bench_matching.py`` run left (as BMP files from a
folder camera, as a camera hands over raw frames; ``--png`` replays the PNGs), each run a fresh process
pinned with ``taskset -c``; with ``--baseline`` that commit's code (a temporary worktree) takes turns with
this tree's under this script, and the ratio of the cycle medians is taken per pair.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import multiprocessing
import os
import queue
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import yaml
from baseline import REPO, commit_of, pair_ratio, run_json, worktree

from service.bundle.archive import write_bundle
from service.daemon.app import Daemon, default_inspector_factory
from service.daemon.config import load_config
from service.modbus.plc_sim import run_plc_sim
from service.vision.result import InspectionResult, PinVerdict, ResultCode


class _ConstantInspector:
    """Accepts every frame after touching its pixels once (mean), like a real first stage would."""

    def __init__(self, bundle):
        self.bundle = bundle

    def inspect(self, image, *, reference_g_T_obj=None):
        v = float(image.mean())
        return InspectionResult(ResultCode.ACCEPT, correction_dx_mm=v / 1000, match_score=0.9, pins=(PinVerdict(0, True),))


def _child(config_path: str, real: bool, port_queue) -> None:
    cfg = load_config(config_path)
    cfg["modbus"]["port"] = 0  # an ephemeral port (a file may not say 0: no PLC could find it), reported to the parent
    if "web" in cfg:  # the page (issue 17 on): an ephemeral port too
        cfg["web"]["port"] = 0
    factory = default_inspector_factory if real else _ConstantInspector

    async def main():
        stop = asyncio.Event()
        d = Daemon(cfg, inspector_factory=factory)
        task = asyncio.create_task(d.run(stop))
        await d.started.wait()
        ready = time.perf_counter()
        try:  # the steady state: the matcher's compiled kernels (issue 19 on) warm up in the background
            from service.vision.kernels import wait_for_compiled
        except ImportError:
            pass
        else:
            if real:
                await asyncio.to_thread(wait_for_compiled, 600)
        web = getattr(d, "web", None)  # the page (issue 17 on)
        port_queue.put((d.endpoint.tcp_address[1], web.address[1] if web else None, ready, time.perf_counter()))
        await task

    asyncio.run(main())


_CHUNK = 500


def _started(ports, child, timeout_s: float = 900.0):
    """The child's (Modbus port, page port, ready, kernels warm) message; an error at once if it died first."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            return ports.get(timeout=1.0)
        except queue.Empty:
            if not child.is_alive():
                raise RuntimeError(f"the daemon process exited with code {child.exitcode} before it started") from None
    raise RuntimeError(f"the daemon did not start within {timeout_s:.0f} s")


def _rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return -1


def _percentile(values, q):
    s = sorted(values)
    return s[min(len(s) - 1, round(q * (len(s) - 1)))]


def _viewer(web_port: int, on, seen_queue, stop, nice: int) -> None:
    """The page's requests (see the module docstring) while ``on`` is set; puts {result_id: (when it had the
    result's JSON, when its overlay) (perf_counter s)} and request counts on ``seen_queue`` at ``stop``."""
    import aiohttp

    os.nice(nice)
    base = f"http://127.0.0.1:{web_port}"
    seen, counts = {}, {"results": 0, "overlay": 0, "live": 0, "live_fresh": 0, "registers": 0, "device": 0}

    async def every(period_s, fn):
        while not stop.is_set():
            if on.is_set():
                await fn()
            await asyncio.sleep(period_s)

    async def main():
        async with aiohttp.ClientSession() as s:
            async def get(path, key):
                async with s.get(base + path) as r:
                    body = await r.read()
                    counts[key] += 1
                    return r, body

            async def follow():
                version = -1
                while not stop.is_set():
                    if not on.is_set():
                        await asyncio.sleep(0.05)
                        version = -1
                        continue
                    r, body = await get("/api/results" + (f"?after={version}" if version >= 0 else ""), "results")
                    doc = json.loads(body)
                    if doc["version"] != version and version >= 0 and doc["last"]:
                        got = seen.setdefault(doc["last"]["result_id"], [time.perf_counter(), None])
                        if doc["has_overlay"] and got[1] is None:
                            await get(f"/api/overlay.jpg?serial={doc['serial']}", "overlay")
                            got[1] = time.perf_counter()
                    version = doc["version"]

            async def live():
                r, _ = await get("/api/live.jpg", "live")
                if r.status == 200 and int(r.headers["X-Age-Ms"]) < 100:
                    counts["live_fresh"] += 1

            async def quiet(path, key):
                await get(path, key)

            await asyncio.gather(follow(), every(0.5, live), every(1.0, lambda: quiet("/api/registers", "registers")),
                                 every(3.0, lambda: quiet("/api/device", "device")),
                                 every(3.0, lambda: quiet("/api/rejects", "device")))

    asyncio.run(main())
    seen_queue.put((seen, counts))


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` (all its threads), from /proc."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _page_run(port: int, web_port: int, cycles: int, block: int, daemon_pid: int, nice: int) -> dict:
    """Blocks of ``block`` cycles, the viewer on in every other one (off first); the daemon's CPU time per
    block too (a figure the other jobs on the machine do not move, unlike the wall-clock times)."""
    ctx = multiprocessing.get_context("fork")
    on, stop, seen_q = ctx.Event(), ctx.Event(), ctx.Queue()
    viewer = ctx.Process(target=_viewer, args=(web_port, on, seen_q, stop, nice), daemon=True)
    viewer.start()
    by_mode = {False: [], True: []}
    cpu = {False: 0.0, True: 0.0}
    viewer_cpu = 0.0
    try:
        for k in range(0, cycles, block):
            page = (k // block) % 2 == 1
            on.set() if page else on.clear()
            time.sleep(0.6)  # the viewer's loops see the switch (and the live view's first frame) before the block
            c0, v0 = _cpu_s(daemon_pid), _cpu_s(viewer.pid)
            out = asyncio.run(run_plc_sim("127.0.0.1", port, cycles=min(block, cycles - k), timeout_s=10))
            cpu[page] += _cpu_s(daemon_pid) - c0
            viewer_cpu += _cpu_s(viewer.pid) - v0
            assert out["ok"], out.get("error")
            by_mode[page] += out["cycles"]
        on.clear()
        time.sleep(0.3)
    finally:
        stop.set()
        seen, counts = seen_q.get(timeout=30)
        viewer.join(10)

    def summary(cs):
        t = [c["trigger_to_valid_ms"] for c in cs]
        return {"cycles": len(cs), "median_ms": statistics.median(t), "p99_ms": _percentile(t, 0.99), "max_ms": max(t)}

    def latency(k):
        ms = [1000 * (seen[c["result_id"]][k] - c["result_valid_at_s"]) for c in by_mode[True]
              if c["result_id"] in seen and seen[c["result_id"]][k] is not None]
        return {"results": len(ms), "of": len(by_mode[True]), "median": statistics.median(ms), "p99": _percentile(ms, 0.99),
                "max": max(ms)} if ms else None

    off, on_ = summary(by_mode[False]), summary(by_mode[True])
    return {
        "trigger_to_valid_without_page": off,
        "trigger_to_valid_with_page": on_,
        "p99_increase_pct": 100 * (on_["p99_ms"] / off["p99_ms"] - 1),
        "daemon_cpu_ms_per_cycle": {"without_page": 1000 * cpu[False] / off["cycles"], "with_page": 1000 * cpu[True] / on_["cycles"]},
        "viewer_cpu_ms_per_cycle": 1000 * viewer_cpu / on_["cycles"],
        "median_increase_pct": 100 * (on_["median_ms"] / off["median_ms"] - 1),
        "page_result_latency_ms": latency(0),  # RESULT_VALID -> the viewer has the result's row and table
        "page_overlay_latency_ms": latency(1),  # RESULT_VALID -> ... and its overlay picture
        "viewer_requests": counts,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=2000)
    ap.add_argument("--bundle", help="a real part bundle (uses service.vision.pipeline.Inspector)")
    ap.add_argument("--set", help="replay folder (a simulated set); default: generated frames")
    ap.add_argument("--frame-size", default="1920x1080", help="generated frames WxH (default 1920x1080)")
    ap.add_argument("--camera", choices=("replay", "folder"), default="replay", help="replay: frame_NNNN.png of a set; "
                    "folder: every image file of a folder")
    ap.add_argument("--png", action="store_true", help="with --parts: replay the sets' PNGs (decoding one costs "
                    "~25 ms CPU here) instead of the same frames as BMP, as a camera hands over raw frames")
    ap.add_argument("--parts", nargs="+", help="per part: its bundle and noisy set from --from, one row each")
    ap.add_argument("--from", dest="source", type=Path, default=Path(".cache/bench_matching"))
    ap.add_argument("--baseline", metavar="REV", help="with --parts: this commit's code and bench_daemon.py in turns")
    ap.add_argument("--runs", type=int, default=2, help="with --parts: runs per part and code")
    ap.add_argument("--cpus", nargs="+", default=["0", "0,1"], help="with --parts: taskset -c lists, one table each")
    ap.add_argument("--page", action="store_true", help="with and without a page viewer, interleaved (issue 17)")
    ap.add_argument("--block", type=int, default=20, help="--page: cycles per block (default 20)")
    ap.add_argument("--viewer-nice", type=int, default=0,
                    help="--page: the viewer's nice value (19: a viewer that takes only CPU the device leaves, as a "
                         "browser on another machine would)")
    args = ap.parse_args()
    if args.parts:
        compare(args)
        return
    started = time.perf_counter()

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        bundle = args.bundle
        w, h = (int(x) for x in args.frame_size.split("x"))
        if bundle is None:  # a contract-valid bundle whose camera is the generated frames' (the stand-in ignores the rest)
            sys.path.insert(0, str(REPO / "tests"))
            from bundle_support import arrays, manifest

            m, a = manifest("bench"), arrays()
            m["camera"].update(width=w, height=h, cx=(w - 1) / 2, cy=(h - 1) / 2)
            m["search"]["window"] = [8, 8, w - 8, h - 8]
            a["finger_mask_bits"] = np.packbits(np.zeros(w * h, bool))
            bundle = str(write_bundle(tmp / "bench.pinb", m, a))
        frames = args.set
        if frames is None:
            (tmp / "frames").mkdir()
            rng = np.random.default_rng(0)
            for i in range(8):
                cv2.imwrite(str(tmp / "frames" / f"frame_{i:04d}.png"), rng.integers(0, 255, (h, w), dtype=np.uint8))
            frames = str(tmp / "frames")
        config = {
            "modbus": {"host": "127.0.0.1"},
            "camera": {"source": args.camera, "path": frames},
            "recipes": [{"number": 1, "bundle": bundle}],
            "startup_recipe": 1,
            "state": {"dir": str(tmp / "state")},
            "bundles": {"allow_unsigned": True},
        }
        (tmp / "pinspect.yaml").write_text(yaml.safe_dump(config))
        ctx = multiprocessing.get_context("fork")
        ports = ctx.Queue()
        child = ctx.Process(target=_child, args=(str(tmp / "pinspect.yaml"), args.bundle is not None, ports), daemon=True)
        child.start()
        port, web_port, ready, warm = _started(ports, child)
        start_s, warm_s = ready - started, warm - started  # fork to an open Modbus port (config, bundle load); kernels warm
        if args.page:
            try:
                asyncio.run(run_plc_sim("127.0.0.1", port, cycles=20, timeout_s=10))  # warm-up
                report = _page_run(port, web_port, args.cycles, args.block, child.pid, args.viewer_nice)
            finally:
                child.terminate()
                child.join(5)
            inspector = "service.vision.pipeline.Inspector" if args.bundle else "constant stand-in"
            print(json.dumps({"inspector": inspector, "frames": args.set or f"generated {args.frame_size}",
                              "viewer_nice": args.viewer_nice, **report}))
            return
        try:
            warm = asyncio.run(run_plc_sim("127.0.0.1", port, cycles=50, timeout_s=10))
            rss = [_rss_kib(child.pid)]
            cyc, wall = [], 0.0
            for start in range(0, args.cycles, _CHUNK):  # RSS sampled every _CHUNK cycles
                t0 = time.perf_counter()
                out = asyncio.run(run_plc_sim("127.0.0.1", port, cycles=min(_CHUNK, args.cycles - start), timeout_s=10))
                wall += time.perf_counter() - t0
                assert out["ok"], out.get("error")
                cyc += out["cycles"]
                rss.append(_rss_kib(child.pid))
        finally:
            child.terminate()
            child.join(5)
    assert warm["ok"], warm.get("error")
    codes: dict = {}
    for c in cyc:
        codes[c["code_name"]] = codes.get(c["code_name"], 0) + 1
    t = [c["trigger_to_valid_ms"] for c in cyc]
    overhead = [c["trigger_to_valid_ms"] - c["device_cycle_ms"] for c in cyc]
    print(
        json.dumps(
            {
                "cycles": len(cyc),
                "start_s": start_s,
                "kernels_warm_s": warm_s,
                "inspector": "service.vision.pipeline.Inspector" if args.bundle else "constant stand-in",
                "frames": args.set or f"generated {args.frame_size}",
                "cycles_per_s": len(cyc) / wall,
                "trigger_to_valid_ms": {"median": statistics.median(t), "p99": _percentile(t, 0.99), "max": max(t)},
                "device_cycle_ms_median": statistics.median(c["device_cycle_ms"] for c in cyc),
                "overhead_ms": {"median": statistics.median(overhead), "p99": _percentile(overhead, 0.99)},
                "codes": codes,
                "rss_kib_every_500_cycles": rss,
                "rss_growth_kib": rss[-1] - rss[0],
            }
        )
    )


def _as_bmp(set_dir: Path, out: str) -> Path:
    """The set's frames as uncompressed BMP files in ``out``, in frame order."""
    for png in sorted(set_dir.glob("frame_*.png")):
        cv2.imwrite(str(Path(out) / f"{png.stem}.bmp"), cv2.imread(str(png), cv2.IMREAD_UNCHANGED))
    return Path(out)


def compare(args) -> None:
    """The per-part table (see the module docstring)."""
    with contextlib.ExitStack() as stack:
        trees = {"current": REPO}
        if args.baseline:
            trees["baseline"] = stack.enter_context(worktree(args.baseline))
        print(f"trigger -> RESULT_VALID ms, PLC polling every 2 ms; {', '.join(f'{k} {commit_of(t)}' for k, t in trees.items())}; "
              f"{args.runs} runs of {args.cycles} cycles per part, each a fresh process; medians over runs; frames: "
              f"{'the sets PNGs (replay)' if args.png else 'BMP (folder camera)'}")
        rows = []
        for cpu in args.cpus:
            print(f"\n`taskset -c {cpu}`\n")
            head = "| part | cycle p50 / p99 (ms) | device cycle p50 (ms) | daemon start / kernels warm (s) | codes |"
            if args.baseline:
                head = ("| part | cycle p50 / p99 (ms) | baseline p50 / p99 (ms) | speed-up p50 / p99 | device cycle p50 (ms) | "
                        "baseline | daemon start / kernels warm (s) | codes | baseline codes |")
            print(head + "\n" + "|---" * (head.count("|") - 1) + "|")
            for name in args.parts:
                bundle = (args.source / name / f"{name}.pinb").resolve()
                frames, camera = (args.source / name / "noisy").resolve(), "replay"
                if not args.png:
                    frames, camera = _as_bmp(frames, stack.enter_context(tempfile.TemporaryDirectory())), "folder"
                per = {k: [] for k in trees}
                for _ in range(args.runs):
                    for k, tree in trees.items():  # this script on either tree's code
                        per[k].append(run_json(tree, [str(Path(__file__).resolve()), "--bundle", str(bundle), "--set",
                                                      str(frames), "--camera", camera, "--cycles", str(args.cycles)], cpu))
                stat = {k: {q: [r["trigger_to_valid_ms"][q] for r in v] for q in ("median", "p99")} for k, v in per.items()}
                med = {k: {q: float(statistics.median(x)) for q, x in v.items()} for k, v in stat.items()}
                c, runs = med["current"], per["current"]
                cells = [f"{c['median']:.1f} / {c['p99']:.1f}"]
                if args.baseline:
                    b = med["baseline"]
                    ratio = [pair_ratio(stat["baseline"][q], stat["current"][q]) for q in ("median", "p99")]
                    cells += [f"{b['median']:.1f} / {b['p99']:.1f}", f"{ratio[0]:.2f}x / {ratio[1]:.2f}x"]
                cells.append(f"{statistics.median(r['device_cycle_ms_median'] for r in runs):.1f}")
                if args.baseline:
                    cells.append(f"{statistics.median(r['device_cycle_ms_median'] for r in per['baseline']):.1f}")
                start_s = statistics.median(r["start_s"] for r in runs)
                warm_s = statistics.median(r["kernels_warm_s"] for r in runs)
                cells += [f"{start_s:.2f} / {warm_s:.2f}", json.dumps(runs[0]["codes"])]
                if args.baseline:
                    cells.append(json.dumps(per["baseline"][0]["codes"]))
                print(f"| {name} | " + " | ".join(cells) + " |", flush=True)
                rows.append({"part": name, "cpus": cpu, **per})
        args.source.mkdir(parents=True, exist_ok=True)
        (args.source / "daemon.json").write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
