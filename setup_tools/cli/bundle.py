"""``pinspect-setup build|inspect-bundle|keygen|evaluate``: the part bundle and its accuracy."""

from __future__ import annotations

from pathlib import Path

from service.core.cli_support import Report, add_json_flag
from service.core.errors import UserError
from setup_tools.cli.common import load_part, load_part_with_pins


def _labelled_part(spec: str, *, units: str | None, grasp_file: str | None, pins_file: str | None, cell, clock,
                   frame_options: dict):
    """(the part with pin labels, the segmentation's warnings): pins given by hand are used as given;
    procedural parts carry them; CAD goes through the pin network.  Loading and segmentation are
    timed as build stages."""
    from setup_tools.build.bundle_builder import separate_pins

    if pins_file:
        with clock.stage("load"):
            part, warnings = load_part_with_pins(spec, pins_file, units=units)
        return separate_pins(part), warnings
    with clock.stage("load"):
        part = load_part(spec, units=units)
    if part.pins:
        return part, []
    from setup_tools.cell.grasp import load_grasp
    from setup_tools.cli.segmentation import quiet_segmentation_log
    from setup_tools.segmentation.instances import grasp_insertion_direction, segment_part

    quiet_segmentation_log()
    with clock.stage("segmentation"):
        direction = None
        if grasp_file:
            direction = grasp_insertion_direction(load_grasp(grasp_file, part, cell.gripper).g_T_obj)
        seg = segment_part(part, insertion_direction=direction, **frame_options)
    if seg.refusal():
        raise UserError(seg.refusal())
    return separate_pins(seg.part), list(seg.warnings)


GRASP_FORMATS = (".yaml", ".yml", ".json")


def _build(args) -> Report:
    from setup_tools.build.bundle_builder import StageClock, build_bundle, check_part_id, load_signing_key
    from setup_tools.cell.description import load_cell
    from setup_tools.cell.grasp import default_grasp, load_grasp
    from setup_tools.cli.segmentation import frame_options

    if args.part_id:
        check_part_id(args.part_id)

    if args.grasp and Path(args.grasp).suffix.lower() not in GRASP_FORMATS:
        raise UserError(f"{args.grasp}: unknown grasp file format '{Path(args.grasp).suffix}' "
                        f"(expected YAML with g_T_obj: {', '.join(GRASP_FORMATS)})")
    key = load_signing_key(args.sign_key) if args.sign_key else None
    cell = load_cell(args.cell)
    with StageClock(show_progress=not args.json) as clock:
        part, warnings = _labelled_part(args.cad, units=args.units, grasp_file=args.grasp, pins_file=args.pins,
                                        cell=cell, clock=clock, frame_options=frame_options(args))
        grasp = load_grasp(args.grasp, part, cell.gripper) if args.grasp else default_grasp(part, cell.gripper)
        cad = Path(args.cad) if Path(args.cad).exists() else None
        report = build_bundle(part, cell, grasp, args.output, pose_name=args.pose, part_id=args.part_id,
                              version=args.version, cad_file=cad, hole_diameter_mm=args.hole_diameter,
                              turn_range_deg=args.turn_range_deg, allow_occluded=args.allow_occluded,
                              allow_poor_pins=args.allow_poor_pins,
                              signing_key=key, sheet_png=args.sheet, clock=clock, warnings=warnings,
                              views=args.views, max_tilt_deg=args.max_tilt_deg)
    return Report(report.to_dict(), report.text())


def _keygen(args) -> Report:
    from setup_tools.build.bundle_builder import write_key_pair

    private, public, hex_key = write_key_pair(args.output)
    return Report({"private_key": str(private), "public_key": str(public), "public_hex": hex_key},
                  f"wrote {private} (private, keep it on the workstation) and {public}\n"
                  f"device config: bundles: {{trusted_keys: [{hex_key}]}}")


def _inspect_bundle(args) -> Report:
    import zipfile

    from service.bundle.archive import SIGNATURE, read_bundle

    keys = tuple(_public_key(k) for k in args.trusted_key)
    b = read_bundle(args.bundle, trusted_keys=keys)
    with zipfile.ZipFile(b.path) as z:
        has_signature = SIGNATURE in z.namelist()
    m = b.manifest
    selection = m["inspection_pose"].get("selection")
    data = {
        "part": m["part"],
        "created": m.get("created"),
        "tool_version": m.get("tool_version"),
        "cad": m.get("cad"),
        "inspection_pose": m["inspection_pose"]["name"],
        "pose_selection": selection,
        "search": m["search"],
        "pins": [{k: p.get(k) for k in ("index", "diameter_mm", "hole_diameter_mm", "allowed_deviation_mm", "inspect", "visibility")}
                 for p in m["pins"]],
        "arrays": {k: list(v.shape) for k, v in sorted(b.arrays.items())},
        "bytes_in_memory": b.nbytes(),
        "preview": b.preview_png is not None,
        "signed": has_signature,
        "signed_by": b.signed_by,
    }
    s = m["search"]
    signature = (f"signed, verified with key {b.signed_by[:16]}..." if b.signed_by else
                 "signed (give --trusted-key to verify)" if has_signature else "not signed")
    chosen = ""
    if selection is not None:
        scores = ", ".join(f"{c['name']} " + ("out of image" if c["status"] == "out_of_image" else
                                              ("" if c.get("complete", True) else "<= ") + f"{100 * c['score']:.0f} %")
                           for c in selection["candidates"])
        chosen = f" ({'forced' if selection['forced'] else 'chosen'}; worst pin visible: {scores})"
    text = "\n".join([
        f"{b.path}: {m['part']['id']} version {m['part']['version']} "
        f"(created {m.get('created')}, tool {m.get('tool_version')}); {signature}",
        f"  inspection pose {data['inspection_pose']}{chosen}",
        f"  search +-{s['dx_mm']} mm, +-{s['dy_mm']} mm, +-{s['dtheta_deg']} deg; {len(b.array('tmpl_angles_deg'))} templates",
        *(f"  pin {p['index']}: diameter {p['diameter_mm']:.2f} mm, hole {p['hole_diameter_mm']:.2f} mm, "
          f"allowed tip deviation {p['allowed_deviation_mm']:.3f} mm"
          + ("" if p["inspect"] is not False else f"; NOT INSPECTED ({100 * p['visibility']:.0f} % visible)")
          for p in data["pins"]),
        f"  {b.nbytes() / 1e6:.1f} MB of arrays" + (", preview image" if data["preview"] else ""),
    ])
    return Report(data, text)


def _public_key(text: str) -> bytes:
    """An ed25519 public key given as 64 hex digits or as a file holding them (``keygen``'s .pub)."""
    from setup_tools.build.bundle_builder import hex_key

    if Path(text).is_file():
        text = Path(text).read_text(errors="replace")
    key = hex_key(text)
    if key is None:
        raise UserError(f"--trusted-key {text.strip()[:70]}: expected an ed25519 public key as 64 hex digits or a .pub file")
    return key


def _evaluate(args) -> Report:
    from service.bundle.archive import read_bundle
    from setup_tools.sim.evaluate import PIN_METHODS, evaluate_set

    result = evaluate_set(read_bundle(args.bundle), args.set, show_progress=not args.json)
    s = result["summary"]
    if not args.frames:
        result.pop("frames_detail")
    text = (
        f"{result['frames']} frames: found {100 * s['found_rate']:.1f} %, within 0.2 mm {100 * s['found_within_0.2mm_rate']:.1f} %\n"
        f"  position error mean {s['pos_err_mean_mm']:.4f} mm, max {s['pos_err_max_mm']:.4f} mm; "
        f"angle max {s['angle_err_max_deg']:.4f} deg; pin tip max {s['tip_err_max_mm']:.4f} mm\n"
        f"  decisions correct {s['decisions_correct']}/{result['frames']} "
        f"(false accepts {s['false_accepts']}, false rejects {s['false_rejects']}; truth: a tip over its limit, seen or not)\n"
        f"  matching p50 {s['match_ms_p50']:.1f} ms, p99 {s['match_ms_p99']:.1f} ms"
    )
    pm = s["pin_methods"]
    text += f"\n  pin methods over {pm['parts']['straight']} straight / {pm['parts']['bent']} bent parts found " \
            f"({pm['parts']['other']} others: bends within the limit or along the line of sight):"
    for method in PIN_METHODS:
        m = pm[method]
        margin = "n/a" if m["margin"] is None else f"{m['margin']:+.3f}"
        auc = "n/a" if m["auc"] is None else f"{m['auc']:.3f}"
        text += (f"\n    {method:<13} margin {margin}, AUC {auc}, at the bundle's cut-off: "
                 f"false rejects {m['false_rejects']}, misses {m['misses']}")
    return Report(result, text)


def add_commands(sub) -> None:
    """Register this group's commands on the ``pinspect-setup`` sub-parser."""
    from setup_tools.cli.segmentation import add_frame_options

    p = sub.add_parser("build", help="CAD (or a procedural part) + grasp + cell -> part bundle")
    p.add_argument("cad", help="CAD file or procedural part name")
    p.add_argument("-o", "--output", required=True, help="bundle file to write (.pinb)")
    p.add_argument("--cell", help="cell description YAML (default: the paper-like cell)")
    p.add_argument("--grasp", help="grasp YAML with g_T_obj (default: automatic grasp on the body)")
    p.add_argument("--pose", help="force this inspection pose, with --views 2 a pair 'a,b' (default: the cell's "
                                  "candidate(s) that show the pins best)")
    p.add_argument("--views", type=int, default=1, choices=(1, 2),
                   help="inspection views per part: 2 picks the pair that sees every pin and best covers bend "
                        "directions, and the device estimates the tilt out of the grasp plane (default 1)")
    p.add_argument("--max-tilt-deg", type=float, default=1.0,
                   help="with --views 2: reject a part tilted out of the grasp plane by more, deg (default 1)")
    p.add_argument("--turn-range-deg", type=float,
                   help="in-hand turn +- about the closing axis for the visibility check, deg (default 20 or the cell's range)")
    p.add_argument("--allow-occluded", action="store_true",
                   help="build even when the pose hides a pin over most of the in-hand range; pins that no "
                        "in-hand state shows are marked inspect: false (the others are checked wherever seen)")
    p.add_argument("--allow-poor-pins", action="store_true",
                   help="build even when the pose's predicted guard band leaves a pin under half its allowed "
                        "deviation (those pins are listed in the report)")
    p.add_argument("--sheet", help="preview sheet PNG of the candidate poses (default: OUTPUT with .poses.png)")
    p.add_argument("--hole-diameter", type=float, help="hole diameter for every pin, mm (default pin + 0.4 mm)")
    p.add_argument("--units", choices=["m", "mm", "in"], help="units of a CAD file that does not state them")
    p.add_argument("--pins", help="pins by hand instead of the network, used as given: YAML with 'pins' (base_mm, "
                                  "tip_mm, diameter_mm each) or 'solids' (STEP solids that are leads); see docs/setup.md")
    p.add_argument("--part-id", help="part id (default: from the part name, e.g. the file name, with characters a "
                                     "store cannot hold replaced by '_')")
    add_frame_options(p)
    p.add_argument("--version", type=int, help="part version (default: the existing OUTPUT's + 1 for the same part, else 1)")
    p.add_argument("--sign-key", help="ed25519 private key file (hex from 'keygen', or PEM) to sign the bundle")
    add_json_flag(p)
    p.set_defaults(func=_build)

    p = sub.add_parser("inspect-bundle", help="summarise a bundle (verifies it first)")
    p.add_argument("bundle")
    p.add_argument("--trusted-key", action="append", default=[],
                   help="ed25519 public key (64 hex digits or a .pub file): the signature must verify with it")
    add_json_flag(p)
    p.set_defaults(func=_inspect_bundle)

    p = sub.add_parser("keygen", help="new ed25519 key pair for signing bundles (KEY and KEY.pub, hex)")
    p.add_argument("-o", "--output", required=True, help="private key file to write (never overwritten); KEY.pub beside it")
    add_json_flag(p)
    p.set_defaults(func=_keygen)

    p = sub.add_parser("evaluate", help="run the device pipeline on a simulated set and score it against the truth "
                                        "(pose, decisions, and per pin method: margin, ROC AUC, errors at the cut-offs)")
    p.add_argument("bundle")
    p.add_argument("set", help="simulated set folder")
    p.add_argument("--frames", action="store_true", help="include per-frame results in the JSON")
    add_json_flag(p)
    p.set_defaults(func=_evaluate)
