"""``pinspect-setup dataset|train|segment|evaluate-segmentation``: the pin network."""

from __future__ import annotations

from pathlib import Path

from service.core.cli_support import Report, add_json_flag
from service.core.errors import UserError
from setup_tools.cli.common import load_part, load_part_with_pins


def _dataset(args) -> Report:
    import json

    from setup_tools.segmentation.dataset import build_dataset, load_split, make_split

    if args.new_split:
        split = make_split(per_library=args.per_library, test_fraction=args.test_fraction, seed=args.seed)
        try:
            Path(args.split).write_text(json.dumps(split, indent=1) + "\n")
        except OSError as exc:
            raise UserError(f"{args.split}: cannot write the split ({exc.strerror or exc})") from None
    summary = build_dataset(load_split(args.split), cache_dir=Path(args.cache_dir), workers=args.workers,
                            show_progress=not args.json)
    text = (f"{summary['train_models']} train and {summary['test_models']} test KiCad models "
            f"({summary['vendor_test_models']} vendor-like), "
            f"{summary['procedural_test_parts']} procedural test parts in {summary['cache_dir']} "
            f"({summary['wall_seconds']:.0f} s)")
    return Report(summary, text)


def _train(args) -> Report:
    try:
        from setup_tools.segmentation.train import TrainConfig, run_training
    except ImportError as exc:
        raise UserError(f"training needs the 'train' extra (torch, onnx): {exc}") from None
    if args.init and not Path(args.init).is_file():
        raise UserError(f"--init {args.init}: no such checkpoint file")
    config = TrainConfig(steps=args.steps, max_minutes=args.max_minutes, validate_every=args.validate_every,
                         lr=args.lr, init=args.init or "", threads=args.threads)
    summary = run_training(config=config, split_path=Path(args.split), cache_dir=Path(args.cache_dir), out=Path(args.out))
    return Report(summary, f"wrote {summary['onnx']} ({summary['steps']} steps, {summary['seconds']:.0f} s, "
                           f"validation accuracy {summary['best_val_accuracy']:.4f})")


def _segment(args) -> Report:
    from setup_tools.cell.description import load_cell
    from setup_tools.cell.grasp import load_grasp
    from setup_tools.segmentation.instances import grasp_insertion_direction, segment_part
    from setup_tools.segmentation.views import write_ply, write_png

    if args.pins:
        if args.grasp:
            raise UserError("--pins with --grasp: hand-given pins are kept as given; leave out --grasp")
        seg = _hand_pins(args)
        part = seg.part
    else:
        part = load_part(args.cad, units=args.units)
        quiet_segmentation_log()
        direction = None
        if args.grasp:
            grasp = load_grasp(args.grasp, part, load_cell(args.cell).gripper)
            direction = grasp_insertion_direction(grasp.g_T_obj)
        seg = segment_part(part, model=args.model, insertion_direction=direction, runs=args.runs,
                           **frame_options(args))
    out = Path(args.out) if args.out else Path(".cache/segment") / part.name
    data = seg.to_dict()
    data["ply"] = str(write_ply(seg.part, out / f"{part.name}_pins.ply"))
    data["png"] = str(write_png(seg.part, out / f"{part.name}_pins.png"))
    source = f"from {args.pins}" if args.pins else f"{seg.seconds:.2f} s"
    lines = [f"{part.name}: {len(seg.pins)} pins ({source})"]
    if "insertion_axis" in data:
        lines.append(f"  leads along {data['insertion_axis']} (the file's frame), seating plane at "
                     f"{data['seating_mm']:.3f} mm along the opposite (--insertion-axis / --seating-z to change)")
    lines += [f"  pin {p['id']:>3}: base {p['base_mm']}  length {p['length_mm']:.2f} mm  "
              f"diameter {p['diameter_mm']:.2f} mm" for p in data["pins"]]
    if seg.dropped_pins:
        lines.append(f"  {len(seg.dropped_pins)} more not along the grasp's insertion direction")
    lines += [f"warning: {w}" for w in seg.warnings]
    if seg.warnings and not args.pins:
        lines.append("check the views; where the pins are wrong, give them by hand with --pins (see docs/setup.md)")
    lines.append(f"views: {data['ply']}  {data['png']}")
    return Report(data, "\n".join(lines))


def _hand_pins(args):
    """The pins of ``--pins`` as a Segmentation (no network run), with the same plausibility warnings."""
    import numpy as np

    from setup_tools.segmentation.instances import Segmentation

    part, warnings = load_part_with_pins(args.cad, args.pins, units=args.units)
    return Segmentation(part, np.arange(len(part.faces)), np.zeros((0, 3)), np.zeros(0),
                        warnings=tuple(warnings), model=f"pins file {args.pins}")


def _evaluate_segmentation(args) -> Report:
    import json

    from setup_tools.segmentation.dataset import load_split
    from setup_tools.segmentation.evaluate import evaluate_split

    result = evaluate_split(load_split(args.split), cache_dir=Path(args.cache_dir), show_progress=not args.json,
                            model=args.model, runs=args.runs)
    if args.output:
        try:
            Path(args.output).write_text(json.dumps(result, indent=1) + "\n")
        except OSError as exc:
            raise UserError(f"{args.output}: cannot write ({exc.strerror or exc})") from None
    rows = []
    for name in ("kicad_test", "vendor_test", "procedural", "procedural_led_header_dsub"):
        m = result[name]
        rows.append(f"{name:<28} models {m['models']:>3}  accuracy {m['point_accuracy']:.4f}  "
                    f"precision {m['pin_precision']:.4f}  recall {m['pin_recall']:.4f}  IoU {m['pin_iou']:.4f}  "
                    f"exact count {m['exact_count_rate']:.3f}  spanning two leads {m['pins_spanning_two_leads']}  "
                    f"median {m['seconds_median']:.2f} s")
    return Report(result, "\n".join(rows))


def frame_options(args) -> dict:
    """segment_part's ``insertion_axis`` / ``seating_mm`` from ``--insertion-axis`` / ``--seating-z``."""
    from setup_tools.segmentation.part_frame import parse_axis

    return {"insertion_axis": None if args.insertion_axis is None else parse_axis(args.insertion_axis),
            "seating_mm": args.seating_z}


AXIS_FLAG = "--insertion-axis"


def axis_values_joined(argv: list[str]) -> list[str]:
    """``argv`` with a value of ``--insertion-axis`` that starts with a minus joined to its flag: argparse
    takes ``-z`` (or ``-0.1,0,-1``) after a flag for another option and refuses the command."""
    out: list[str] = []
    for token in argv:
        if out and out[-1] == AXIS_FLAG and token.startswith("-") and not token.startswith("--"):
            out[-1] = f"{AXIS_FLAG}={token}"
        else:
            out.append(token)
    return out


def quiet_segmentation_log() -> None:
    """The segmentation's warnings come back in the command's report: not once more on stderr through
    logging's last-resort handler."""
    import logging

    log = logging.getLogger("setup_tools.segmentation")
    if not log.handlers:
        log.addHandler(logging.NullHandler())


def add_frame_options(p) -> None:
    """``--insertion-axis`` and ``--seating-z``: the part's frame where its geometry cannot decide it."""
    p.add_argument(AXIS_FLAG, help="the direction the leads point in the CAD file's frame (-z, +x, ... or "
                                            "'x,y,z'; default: found from the geometry)")
    p.add_argument("--seating-z", type=float, help="the seating plane (where the body meets the board), mm along the "
                                                   "opposite of the insertion axis (default: found from the geometry)")


def add_commands(sub) -> None:
    """Register this group's commands on the ``pinspect-setup`` sub-parser."""
    from setup_tools.segmentation import CACHE_DIR, DEFAULT_MODEL, SPLIT_FILE

    p = sub.add_parser("dataset", help="labelled pin clouds from the KiCad models of the split (+ procedural)")
    p.add_argument("--split", default=str(SPLIT_FILE), help="split file (default: the committed one)")
    p.add_argument("--new-split", action="store_true", help="draw a new split into --split first")
    p.add_argument("--per-library", type=int, default=28, help="models drawn per library for a new split")
    p.add_argument("--test-fraction", type=float, default=0.2, help="share held out for test in a new split")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--cache-dir", default=str(CACHE_DIR), help=f"output folder (default {CACHE_DIR})")
    p.add_argument("--workers", type=int, default=2, help="processes loading STEP files (default 2)")
    add_json_flag(p)
    p.set_defaults(func=_dataset)

    p = sub.add_parser("train", help="train the pin network and export it to ONNX (needs the train extra)")
    p.add_argument("--steps", type=int, default=3600, help="training steps (default 3600)")
    p.add_argument("--max-minutes", type=float, default=70.0, help="wall-time limit; the schedule anneals by it")
    p.add_argument("--validate-every", type=int, default=200, help="steps between checkpoint selections")
    p.add_argument("--lr", type=float, default=2e-3, help="peak learning rate (default 2e-3)")
    p.add_argument("--init", help="checkpoint (.pt) to start from, e.g. the best.pt of a run cut by its time limit")
    p.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    p.add_argument("--split", default=str(SPLIT_FILE))
    p.add_argument("--cache-dir", default=str(CACHE_DIR))
    p.add_argument("--out", default=str(DEFAULT_MODEL), help="ONNX file to write")
    add_json_flag(p)
    p.set_defaults(func=_train)

    p = sub.add_parser("segment", help="find the pins of a CAD model (ONNX network, vertex vote, instances)")
    p.add_argument("cad", help="CAD file (STEP, STL, PLY, OBJ, GLB) or a procedural part name")
    p.add_argument("--grasp", help="grasp YAML: keep only pins along its insertion direction (g's -y)")
    p.add_argument("--cell", help="cell description YAML, for the gripper of --grasp (default: the paper-like cell)")
    p.add_argument("--units", choices=["m", "mm", "in"], help="units of a mesh file that does not state them")
    p.add_argument("--model", default=str(DEFAULT_MODEL), help="ONNX pin network (default: the shipped one)")
    p.add_argument("--runs", type=int, help="point clouds (turned about z) averaged (default: 4..12 by surface area)")
    p.add_argument("--pins", help="pins by hand instead of the network: YAML with 'pins' (base_mm, tip_mm, diameter_mm "
                                  "each) or 'solids' (STEP solids that are leads); see docs/setup.md")
    add_frame_options(p)
    p.add_argument("--out", help="folder for the coloured PLY and the PNG (default .cache/segment/NAME)")
    add_json_flag(p)
    p.set_defaults(func=_segment)

    p = sub.add_parser("evaluate-segmentation", help="score the pin network on the test split and procedural parts")
    p.add_argument("--model", default=str(DEFAULT_MODEL))
    p.add_argument("--split", default=str(SPLIT_FILE))
    p.add_argument("--cache-dir", default=str(CACHE_DIR))
    p.add_argument("--runs", type=int, help="point clouds per part (default: 4..12 by surface area)")
    p.add_argument("--output", help="also write the full result (per model) as JSON here")
    add_json_flag(p)
    p.set_defaults(func=_evaluate_segmentation)
