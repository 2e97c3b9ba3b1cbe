"""One fresh process of a speed or accuracy comparison (``benchmarks/baseline.py``): run under any
commit's tree (``PYTHONPATH=TREE``), it uses only what every recent commit has (``read_bundle``,
``Inspector``, ``evaluate_set``) and prints one JSON line.

    python benchmarks/run_inspector.py time BUNDLE SET [--frames N] [--hide scipy]
        start (imports, bundle load, the inspector), until the compiled kernels are warm (where the
        commit has them: they warm up in the background, frames wait for them here), the loaded inspector's memory
        (a second inspector of the bundle, tracemalloc: what each further bundle costs), the process'
        RSS, and per frame the pose time (search, second opinion, whole-pin refit: ``match`` +
        ``second_opinion`` + ``polish``), the pin check's, the whole inspection's and its CPU time
        (the thread's: what the neighbours' load on a shared machine does not add), then the pose alone
        (search and whole-lead refit) in CPU time, frames decoded beforehand.
    python benchmarks/run_inspector.py evaluate BUNDLE SET
        ``evaluate_set``'s summary and per frame the code and pin verdicts.
"""

from __future__ import annotations

import time

T0 = time.perf_counter()

import argparse  # noqa: E402
import json  # noqa: E402
import resource  # noqa: E402
import sys  # noqa: E402
import tracemalloc  # noqa: E402
from pathlib import Path  # noqa: E402

POSE_STAGES = ("match", "second_opinion", "polish")


def _rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def time_inspections(bundle_path: str, set_dir: str, frames: int) -> dict:
    import cv2

    from service.bundle.archive import read_bundle
    from service.vision.pipeline import Inspector

    bundle = read_bundle(bundle_path)
    inspector = Inspector(bundle)
    start_s = time.perf_counter() - T0
    try:  # compiled kernels warm up in the background (commits from issue 19 on): wait, and say how long
        from service.vision.kernels import wait_for_compiled
    except ImportError:
        compiled, warm_s = False, 0.0
    else:
        compiled, warm_s = wait_for_compiled(600), time.perf_counter() - T0
    rss_loaded = _rss_mb()
    tracemalloc.start()
    second = Inspector(read_bundle(bundle_path))
    loaded_mb = tracemalloc.get_traced_memory()[0] / 1e6
    tracemalloc.stop()
    del second
    paths = sorted(Path(set_dir).glob("frame_*.png"))[:frames]
    images = [cv2.imread(str(p), cv2.IMREAD_UNCHANGED) for p in paths]
    inspector.inspect(images[0])  # the first call's one-off costs are the start's, not a frame's
    pose, pins, total, cpu, codes = [], [], [], [], {}
    for image in images:
        t = time.thread_time()
        r = inspector.inspect(image)
        cpu.append(1000 * (time.thread_time() - t))
        pose.append(sum(r.timings_ms.get(k, 0.0) for k in POSE_STAGES))
        pins.append(r.timings_ms.get("pins", 0.0))
        total.append(r.timings_ms["total"])
        codes[r.code.name] = codes.get(r.code.name, 0) + 1
    pose_cpu = []  # the pose alone once more, in the thread's CPU time: search and whole-lead refit
    model = inspector.model
    for image in images:
        t = time.thread_time()
        frame = model.prepare(image)
        model.polish(frame, model.match(frame))
        pose_cpu.append(1000 * (time.thread_time() - t))
    return {"start_s": start_s, "pose_cpu_ms": pose_cpu, "compiled": compiled, "warm_s": warm_s,
            "loaded_mb": loaded_mb, "rss_loaded_mb": rss_loaded,
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, "pose_ms": pose,
            "pins_ms": pins, "inspect_ms": total, "inspect_cpu_ms": cpu, "codes": codes}


def evaluate(bundle_path: str, set_dir: str) -> dict:
    from service.bundle.archive import read_bundle
    from setup_tools.sim.evaluate import evaluate_set

    out = evaluate_set(read_bundle(bundle_path), set_dir, show_progress=False)
    frames = [{"code": f["code"], "pins": [p["ok"] for p in f.get("pins", [])],
               "pos_err_mm": f.get("pos_err_mm"), "metric": [p["scores"]["metric"] for p in f.get("pins", [])]}
              for f in out["frames_detail"]]
    return {"summary": out["summary"], "frames": frames}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mode", choices=("time", "evaluate"))
    ap.add_argument("bundle")
    ap.add_argument("set")
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--hide", nargs="*", default=[], help="modules to make unimportable, as on a device without them "
                    "(numba imports scipy when it can: the device has none)")
    args = ap.parse_args()
    for name in args.hide:
        sys.modules[name] = None
    result = time_inspections(args.bundle, args.set, args.frames) if args.mode == "time" else evaluate(args.bundle, args.set)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
