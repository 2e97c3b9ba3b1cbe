"""Simulation speed: frames/s for 1920x1080 sets, rendering + disturbances + PNG + truth included.

Goal (issue 2): >= 10 frames/s for a >= 20k-triangle part (dsub9-dense) on the 2-core machine, a 200-frame set in < 30 s.
Usage: python benchmarks/bench_simulate.py [--frames 200] [--runs 3] [--parts dsub9 led5mm]
Prints one line per part and run, then the medians as a Markdown table row for the README.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from setup_tools.cell.description import default_cell
from setup_tools.cell.grasp import default_grasp
from setup_tools.parts import make_part
from setup_tools.sim.render import Renderer
from setup_tools.sim.scene import CellScene, InHandState
from setup_tools.sim.sensor import DisturbanceRange
from setup_tools.sim.simulate import BendRange, SimulationSpec, simulate_set


def dense(part, min_faces: int = 20000):
    """The part with every triangle split in four until it has >= ``min_faces`` (labels carried over)."""
    import trimesh.remesh

    v, f, labels, mats, groups = part.vertices_mm, part.faces, part.face_labels, part.face_materials, part.face_groups
    while len(f) < min_faces:
        v, new_f, children = trimesh.remesh.subdivide(v, f, return_index=True)
        parent = np.empty(len(new_f), dtype=np.int64)
        for old, new in children.items():
            parent[new] = old
        f, labels, mats, groups = new_f, labels[parent], mats[parent], groups[parent]
    return replace(part, name=f"{part.name}-dense", vertices_mm=v, faces=f, face_labels=labels, face_materials=mats,
                   face_groups=groups, vertex_normals=None)


def render_ms(part, cell, grasp, *, jitter: int, n: int = 30) -> float:
    scene = CellScene(cell, part, grasp, cell.pose(None))
    with Renderer(cell.camera, jitter=jitter) as r:
        times = []
        for i in range(n):
            items = scene.items(part, InHandState(dx_mm=0.05 * i).g_T_obj(grasp))
            t = time.perf_counter()
            r.render(items, lighting=cell.lighting)
            times.append(time.perf_counter() - t)
    return 1000 * float(np.median(times[3:]))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--parts", nargs="+", default=["dsub9-dense", "dsub9", "led5mm", "header_2x5"],
                    help="part names; NAME-dense subdivides NAME to >= 20k triangles")
    args = ap.parse_args()
    cell = default_cell()
    rows = []
    for name in args.parts:
        part = dense(make_part(name[: -len("-dense")])) if name.endswith("-dense") else make_part(name)
        grasp = default_grasp(part, cell.gripper)
        for jitter in (4, 1):
            spec = SimulationSpec(
                frames=args.frames,
                bends=BendRange(fraction=0.5),
                disturbances=DisturbanceRange(noise_sigma=3.0, blur_sigma_px=1.0, exposure=0.3, vignetting=0.2),
                jitter=jitter,
            )
            seconds = []
            for run in range(args.runs):
                with tempfile.TemporaryDirectory() as tmp:
                    s = simulate_set(part, cell, grasp, spec, Path(tmp) / "set", show_progress=False)
                seconds.append(s["seconds"])
                print(f"{name} jitter {jitter}: run {run + 1}: {args.frames} frames in {s['seconds']:.2f} s "
                      f"({s['frames_per_s']:.1f} frames/s)", flush=True)
            med = statistics.median(seconds)
            rows.append((name, len(part.faces), jitter, render_ms(part, cell, grasp, jitter=jitter), args.frames / med, med))
    print("\n| part | triangles | anti-aliasing passes | render only, ms (median) "
          "| frames/s, whole set (median of runs) | 200-frame set, s |")
    print("|---|---|---|---|---|---|")
    for name, tris, jitter, rms, fps, _set_s in rows:
        print(f"| {name} | {tris} | {jitter} | {rms:.1f} | {fps:.1f} | {200 / fps:.1f} |")


if __name__ == "__main__":
    main()
