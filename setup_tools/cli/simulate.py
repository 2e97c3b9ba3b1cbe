"""``pinspect-setup simulate``: render a ground-truth inspection set."""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

from service.core.cli_support import Report, add_json_flag
from service.core.errors import UserError
from setup_tools.cli.common import load_part


def _range_pair(text: str) -> tuple[float, float]:
    """'A:B' or 'A' (meaning 0:A) -> (A, B) floats."""
    try:
        parts = [float(x) for x in text.split(":")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected MIN:MAX in degrees, got '{text}'") from None
    if len(parts) == 1:
        return 0.0, parts[0]
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(f"expected MIN:MAX in degrees, got '{text}'")
    return parts[0], parts[1]


def _as_bundled(args):
    """(the part labelled with the bundle's pins, the bundle's grasp, its inspection poses' names): the set
    shows the part exactly as the bundle about to be deployed sees it, straight or bent, for any CAD."""
    import hashlib

    import numpy as np

    from service.bundle.archive import read_bundle
    from service.bundle.contract import view_names
    from setup_tools.cad.mesh import METAL, PLASTIC, Pin
    from setup_tools.cell.grasp import Grasp
    from setup_tools.segmentation.pins_file import pin_face_labels

    if args.grasp:
        raise UserError("--bundle with --grasp: the set is rendered with the bundle's grasp; leave out --grasp")
    manifest = read_bundle(args.bundle).manifest
    cad = manifest.get("cad")
    if cad is not None and (not Path(args.part).is_file()
                            or hashlib.sha256(Path(args.part).read_bytes()).hexdigest() != cad["sha256"]):
        raise UserError(f"{args.part}: not the CAD file {args.bundle} was built from ({cad['file']}); give that file")
    part = load_part(args.part, units=args.units)
    pins = tuple(Pin(p["index"], np.array(p["base_mm"], dtype=np.float64), np.array(p["tip_mm"], dtype=np.float64),
                     float(p["diameter_mm"])) for p in manifest["pins"])
    labels = pin_face_labels(part, pins)
    part = replace(part, face_labels=labels, face_materials=np.where(labels > 0, METAL, PLASTIC), pins=pins)
    g = manifest["grasp"]
    return part, Grasp(np.array(g["g_T_obj"], dtype=np.float64), float(g["gap_mm"]), source="bundle"), view_names(manifest)


def _turn(text: str) -> tuple[float, float]:
    """'AZ,EL' degrees -> (AZ, EL) floats."""
    try:
        az, el = (float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected AZ,EL in degrees, got '{text}'") from None
    return az, el


def _simulate(args) -> Report:
    from setup_tools.cell.description import InHandRange, load_cell
    from setup_tools.cell.grasp import default_grasp, load_grasp
    from setup_tools.sim.appearance import AppearanceRange
    from setup_tools.sim.contact_sheet import write_contact_sheet
    from setup_tools.sim.sensor import DisturbanceRange
    from setup_tools.sim.simulate import BendRange, SimulationSpec, simulate_set

    cell = load_cell(args.cell)
    poses = tuple(n.strip() for n in args.views.split(",")) if args.views else ()
    if args.bundle:
        part, grasp, bundled = _as_bundled(args)
        if not args.pose and not poses:  # where the bundle inspects, not the cell's first pose
            poses = tuple(bundled) if len(bundled) > 1 else ()
            args.pose = bundled[0]
    else:
        part = load_part(args.part, units=args.units)
        grasp = load_grasp(args.grasp, part, cell.gripper) if args.grasp else default_grasp(part, cell.gripper)
    slip = None
    if any(v is not None for v in (args.dx_mm, args.dy_mm, args.dtheta_deg)):
        r = cell.in_hand_range
        slip = InHandRange(
            dx_mm=r.dx_mm if args.dx_mm is None else args.dx_mm,
            dy_mm=r.dy_mm if args.dy_mm is None else args.dy_mm,
            dtheta_deg=r.dtheta_deg if args.dtheta_deg is None else args.dtheta_deg,
        )
    if args.bent_fraction > 0 and not part.pins:
        raise UserError(f"{args.part}: bent pins need a part with known pins (a procedural part)")
    try:
        disturbances = DisturbanceRange(
            noise_sigma=args.noise, blur_sigma_px=args.blur, exposure=args.exposure, gain=args.gain,
            vignetting=args.vignetting,
        )
    except ValueError as e:
        raise UserError(f"disturbances: {e}") from None
    looks = None
    if args.randomize_appearance:
        looks = AppearanceRange()
        if args.min_contrast is not None:
            if args.min_contrast < 0:
                raise UserError(f"--min-contrast must be >= 0, got {args.min_contrast}")
            looks = replace(looks, min_contrast=args.min_contrast)
    spec = SimulationSpec(
        frames=args.frames,
        seed=args.seed,
        slip=slip,
        tilt_deg=args.tilt_deg,
        bends=BendRange(fraction=args.bent_fraction, pins=args.bent_pins, angle_deg=args.bend_deg,
                        direction_deg=args.bend_direction_deg),
        disturbances=disturbances,
        bit_depth=args.bit_depth,
        protocol=args.protocol,
        pose=args.pose,
        views=poses,
        jitter=1 if args.fast else 4,
        appearance=looks,
        shading=args.appearance_model,
        camera_turn_deg=args.camera_turn_deg,
    )
    summary = simulate_set(part, cell, grasp, spec, args.out, overwrite=args.overwrite,
                           show_progress=not args.json, part_source=args.part)
    if args.contact_sheet:
        summary["contact_sheet"] = str(write_contact_sheet(args.out, Path(args.out) / "contact_sheet.png"))
    text = (
        f"{summary['frames']} frames of {summary['part']} in {summary['out']} "
        f"({summary['seconds']:.1f} s, {summary['frames_per_s']:.1f} frames/s)"
    )
    if "contact_sheet" in summary:
        text += f"\ncontact sheet: {summary['contact_sheet']}"
    return Report(summary, text)


def add_commands(sub) -> None:
    """Register this group's commands on the ``pinspect-setup`` sub-parser."""
    p = sub.add_parser("simulate", help="render a ground-truth inspection set")
    p.add_argument("part", help="procedural part name (see 'parts list') or a CAD file")
    p.add_argument("--out", required=True, help="output folder (frames, truth files, set.json)")
    p.add_argument("--frames", type=int, default=20, help="number of frames (default 20)")
    p.add_argument("--protocol", choices=["paper"], help="paper: a calibration pose plus 12 known offsets")
    p.add_argument("--cell", help="cell description YAML (default: the paper-like cell)")
    p.add_argument("--grasp", help="grasp YAML with g_T_obj (default: automatic grasp on the body)")
    p.add_argument("--bundle", help="render the part as this bundle labelled it: its pins and its grasp (PART is the "
                                    "CAD file it was built from, or the procedural part's name)")
    p.add_argument("--pose", help="inspection pose name from the cell (default: the bundle's with --bundle, else the "
                                  "cell's first)")
    p.add_argument("--views", help="several inspection poses 'a,b': every frame rendered in each, the same in-hand state "
                                   "(frame_NNNN.png the first, frame_NNNN.viewK.png the others)")
    p.add_argument("--units", choices=["m", "mm", "in"], help="units of a CAD file that does not state them")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--dx-mm", type=float, help="in-hand slip +- along grasp x, mm (default: the cell's)")
    p.add_argument("--dy-mm", type=float, help="in-hand slip +- along grasp y, mm (default: the cell's)")
    p.add_argument("--dtheta-deg", type=float, help="in-hand turn +- about the closing axis, deg (default: the cell's)")
    p.add_argument("--tilt-deg", type=float, default=0.0, help="max tilt out of the grasp plane, deg (default 0)")
    p.add_argument("--bent-fraction", type=float, default=0.0, help="share of frames with bent pins, 0..1")
    p.add_argument("--bent-pins", type=int, default=1, help="bent pins per bent part (default 1)")
    p.add_argument("--bend-deg", type=_range_pair, default=(2.0, 15.0), help="bend angle range MIN:MAX, deg")
    p.add_argument("--bend-direction-deg", type=float, help="bend direction, deg (default: random per pin)")
    p.add_argument("--noise", type=float, default=0.0, help="sensor noise sigma, 8-bit grey levels")
    p.add_argument("--blur", type=float, default=0.0, help="blur sigma, px")
    p.add_argument("--exposure", type=float, default=0.0, help="exposure change +- relative, e.g. 0.3")
    p.add_argument("--gain", type=float, default=0.0, help="gain change +- relative")
    p.add_argument("--vignetting", type=float, default=0.0, help="max corner brightness loss, 0..1")
    p.add_argument("--bit-depth", type=int, choices=[8, 16], default=8)
    p.add_argument("--randomize-appearance", action="store_true",
                   help="draw materials, background, finger grey and lights per frame (ranges in set.json)")
    p.add_argument("--min-contrast", type=float,
                   help="with --randomize-appearance: redraw a look whose leads or body differ from the background "
                        "by less than this radiance (default 0.08 = 16 grey levels; 0: keep every draw)")
    p.add_argument("--appearance-model", choices=["phong", "heldout"], default="phong",
                   help="shading: phong (the set-up's own, default) or heldout (Oren-Nayar + GGX, ring lights; "
                        "never used by a set-up step)")
    p.add_argument("--camera-turn-deg", type=_turn, default=(0.0, 0.0), metavar="AZ,EL",
                   help="render with the camera turned about the centre of its view by AZ,EL deg (a real camera off "
                        "its calibrated pose; the truth files keep the real pose)")
    p.add_argument("--contact-sheet", action="store_true", help="also write contact_sheet.png into the set")
    p.add_argument("--fast", action="store_true",
                   help="one anti-aliasing pass instead of four (~3x faster; edges to 1/4 px: not for accuracy sets)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    add_json_flag(p)
    p.set_defaults(func=_simulate)
