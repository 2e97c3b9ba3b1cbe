"""What hostile bundles of issue 20's sizes cost `pinspect bundle verify` / `install`: peak RSS and seconds.

Each file is generated with honest checksums (``tests/bundle_support.py``) and each command runs in a
fresh process of its own; the last row is the largest bundle the contract's caps let through, installed.

    python benchmarks/bench_hostile_bundles.py [--out .cache/hostile]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from bundle_support import arrays, billion_laughs, command_peaks, make_bundle, manifest, members, points_member, stream_zip, with_manifest  # noqa: E402

from service.bundle.archive import write_bundle  # noqa: E402
from service.bundle.contract import SYMBOL_LIMITS  # noqa: E402

_POINT_ARRAYS = ("tmpl_points_obj", "tmpl_tangents_obj", "tmpl_far_points_obj", "tmpl_flip_normals_obj")


def hostile_files(out: Path) -> dict:
    good = make_bundle(out / "good.pinb")
    m = {n: d for n, d in members(good).items() if n != "SHA256SUMS"}
    real = yaml.safe_dump(manifest(), sort_keys=False)
    rows = 255 * 2**20 // 12
    at_caps = arrays()
    n = SYMBOL_LIMITS["N"]
    for name in _POINT_ARRAYS:
        at_caps[name] = np.zeros((n, 3), np.float32)
    at_caps["tmpl_labels"], at_caps["tmpl_refine"] = np.zeros(n, np.int16), np.ones(n, np.uint8)
    at_caps["tmpl_offsets"] = np.array([0, n])
    return {
        "four 255 MB arrays": stream_zip(out / "arrays.pinb", {k: v for k, v in m.items() if k[7:-4] not in _POINT_ARRAYS},
                                         {f"arrays/{a}.npy": points_member(rows) for a in _POINT_ARRAYS}),
        "200 MB manifest": stream_zip(out / "manifest.pinb", {k: v for k, v in m.items() if k != "manifest.yaml"},
                                      {"manifest.yaml": (real.encode(), 200 * 2**20)}),
        "billion laughs": with_manifest(billion_laughs() + real, good, out, "laughs.pinb"),
        "100,000 nested [": with_manifest(real + "x: " + "[" * 100_000 + "]" * 100_000 + "\n", good, out, "deep.pinb"),
        "a million YAML nodes": with_manifest(real.replace("inspection:\n", "inspection:\n  setup: [" + "0," * 10**6 + "0]\n"),
                                              good, out, "nodes.pinb"),
        "largest the caps allow": write_bundle(out / "at-caps.pinb", manifest(), at_caps),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", help="folder for the generated files (default: a temporary one)")
    args = parser.parse_args(argv)
    out = Path(args.out or tempfile.mkdtemp(prefix="pinspect-hostile-"))
    out.mkdir(parents=True, exist_ok=True)
    config = out / "pinspect.yaml"
    config.write_text(yaml.safe_dump({"camera": {"source": "replay", "path": "frames"}, "state": {"dir": str(out / "state")},
                                      "bundles": {"allow_unsigned": True}}))  # the content checks alone
    print(f"{'file':<24} {'file MB':>8} {'command':<8} {'exit':>4} {'seconds':>8} {'peak RSS MB':>12}")
    for name, path in hostile_files(out).items():
        for command in ("verify", "install"):
            (run,), peak_mb = command_peaks([["bundle", command, str(path), "--config", str(config)]])
            print(f"{name:<24} {path.stat().st_size / 2**20:>8.2f} {command:<8} {run['rc']:>4} {run['s']:>8.2f} {peak_mb:>12.0f}")
    (baseline,), peak_mb = command_peaks([["version"]])
    print(f"{'(pinspect version)':<24} {'':>8} {'':<8} {baseline['rc']:>4} {baseline['s']:>8.2f} {peak_mb:>12.0f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
