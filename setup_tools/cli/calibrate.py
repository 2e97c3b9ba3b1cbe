"""``pinspect-setup calibrate intrinsics|hand-eye``: the cell calibration."""

from __future__ import annotations

import sys
from pathlib import Path

from service.core.cli_support import Report, add_json_flag
from service.core.errors import UserError


def _calibrate_intrinsics(args) -> Report:
    import cv2

    from setup_tools.calibration.board import detect_images, parse_board_spec
    from setup_tools.calibration.cell_file import merge_camera, write_camera_file
    from setup_tools.calibration.intrinsics import calibrate_intrinsics, coverage, coverage_image

    board = parse_board_spec(args.board)
    detections, size = detect_images(args.images, board, show_progress=not args.json)
    result = calibrate_intrinsics(
        detections, list(args.images), board, size, dist_coeffs=args.dist_coeffs, drop_outliers=args.drop_outliers
    )
    out = write_camera_file(args.output, result.camera, rms_px=result.rms_px)
    picture = Path(args.coverage) if args.coverage else out.with_suffix(".coverage.png")
    if not cv2.imwrite(str(picture), coverage_image(result.camera, detections)):
        raise UserError(f"{picture}: cannot write the coverage picture (use a .png path in a writable folder)")
    share = coverage(result.camera, detections)
    notes = []
    if args.cell:
        merge_camera(args.cell, result.camera, rms_px=result.rms_px)
        notes.append(f"camera section of {args.cell} replaced (YAML comments in that file are not kept)")
    if share < 0.5:
        notes.append(f"corners cover only {share:.0%} of the image: distortion is extrapolated outside; add views near the image edges")
    cam = result.camera.to_dict()
    data = {
        "board": board.describe(), "camera": cam, "rms_px": result.rms_px, "std_px": result.std_px, "coverage": share,
        "views": [vars(v) for v in result.views], "outliers": result.outliers, "board_not_found": result.missing,
        "output": str(out), "coverage_picture": str(picture), "cell": args.cell, "notes": notes,
    }
    used = sum(v.used for v in result.views)
    lines = [
        f"{used} of {len(result.views)} views used, RMS {result.rms_px:.3f} px, corners cover {share:.0%} of the image",
        f"fx {cam['fx']:.2f} +- {result.std_px['fx']:.2f}  fy {cam['fy']:.2f} +- {result.std_px['fy']:.2f}  "
        f"cx {cam['cx']:.2f} +- {result.std_px['cx']:.2f}  cy {cam['cy']:.2f} +- {result.std_px['cy']:.2f} px",
        "dist " + " ".join(f"{d:.5f}" for d in cam["dist"]),
    ]
    lines += [f"outlier view kept (--drop-outliers solves without it): {v.name} RMS {v.rms_px:.3f} px" if v.used
              else f"outlier view dropped: {v.name} RMS {v.rms_px:.3f} px" for v in result.views if v.outlier]
    if result.missing:
        lines.append(f"board not found in: {', '.join(result.missing)}")
    lines += [f"wrote {out}", f"coverage picture: {picture}"] + notes
    return Report(data, "\n".join(lines))


def _calibrate_hand_eye(args) -> Report:
    from service.core import transforms as T
    from setup_tools.calibration.board import detect_images, parse_board_spec
    from setup_tools.calibration.cell_file import write_hand_eye
    from setup_tools.calibration.hand_eye import calibrate_hand_eye, match_poses, read_robot_poses
    from setup_tools.cell.description import load_cell

    cell = load_cell(args.cell)
    board = parse_board_spec(args.board)
    base_T_tcp = match_poses(read_robot_poses(args.poses), list(args.images), source=args.poses)
    detections, size = detect_images(args.images, board, show_progress=not args.json)
    if size != cell.camera.size:
        raise UserError(
            f"{args.cell}: the images are {size[0]}x{size[1]} but the cell's camera is {cell.camera.width}x{cell.camera.height}: "
            "run 'calibrate intrinsics' on images of this camera first (with --cell)"
        )
    notes = []
    if cell.raw["camera"]["rms_px"] is None:
        notes.append(f"{args.cell}: the camera section carries no rms_px, i.e. it is not from 'calibrate intrinsics': "
                     "the result is only as good as those intrinsics")
    result = calibrate_hand_eye(cell.camera, board, detections, base_T_tcp, list(args.images))
    written = write_hand_eye(args.cell, result.base_T_cam)
    notes.append(f"{args.cell} rewritten: robot.base_T_cam" + (f" and cam_T_g of {', '.join(written)}" if written else "")
                 + " (YAML comments in that file are not kept)")
    if result.rms_px > 0.5:
        notes.append(f"RMS {result.rms_px:.2f} px is high: "
                     "check the intrinsics, the board spec and that each robot pose belongs to its image")
    if not written:
        notes.append("no inspection pose has base_T_tcp: "
                     "add the robot's tool pose per inspection pose and robot.tcp_T_g, then run again to get cam_T_g")
    cam_centre = result.base_T_cam[:3, 3]
    data = {
        "board": board.describe(), "base_T_cam": result.base_T_cam.tolist(), "tcp_T_board": result.tcp_T_board.tolist(),
        "rms_px": result.rms_px, "start_method": result.start, "methods_rms_px": result.methods,
        "residuals": [vars(r) for r in result.residuals], "cam_T_g": {k: v.tolist() for k, v in written.items()},
        "cell": args.cell, "notes": notes,
    }
    lines = [
        f"camera in the robot base at ({cam_centre[0]:.2f}, {cam_centre[1]:.2f}, {cam_centre[2]:.2f}) mm, "
        f"RMS {result.rms_px:.3f} px (refined from {result.start}; "
        + ", ".join(f"{k} {v:.3f}" for k, v in result.methods.items() if k != "refined") + " px)",
    ]
    for r in result.residuals:
        lines.append(f"  {r.name}: board not found" if r.rms_px is None else
                     f"  {r.name}: {r.rms_px:.3f} px, PnP off by {r.translation_mm:.3f} mm / {r.rotation_deg:.3f} deg")
    for name, m in written.items():
        t = T.apply(m, [[0.0, 0.0, 0.0]])[0]
        lines.append(f"cam_T_g of {name}: grasp origin at ({t[0]:.2f}, {t[1]:.2f}, {t[2]:.2f}) mm in the camera")
    return Report(data, "\n".join(lines + notes))


def _no_action(cal) -> Report:
    """``calibrate`` alone: its own help (the actions), not the top-level one, and exit status 2."""
    cal.print_help(sys.stderr)
    raise UserError("calibrate needs an ACTION: intrinsics or hand-eye")


def add_commands(sub) -> None:
    """Register this group's commands on the ``pinspect-setup`` sub-parser."""
    cal = sub.add_parser("calibrate", help="cell calibration: camera intrinsics, camera-to-robot (hand-eye)")
    csub = cal.add_subparsers(metavar="ACTION")
    cal.set_defaults(func=lambda args: _no_action(cal))
    board_help = ("board: charuco:squares=11x8,square_mm=8,marker_mm=6,dict=DICT_5X5_100 | "
                  "chessboard:inner=9x6,square_mm=20 | a board YAML file")
    p = csub.add_parser("intrinsics", help="camera matrix and distortion from board images")
    p.add_argument("images", nargs="+", help="board images (15 or more recommended)")
    p.add_argument("--board", required=True, help=board_help)
    p.add_argument("-o", "--output", required=True, help="camera YAML to write (a cell file holding the camera section)")
    p.add_argument("--cell", help="also replace the camera section of this cell file (created when missing)")
    p.add_argument("--coverage", help="coverage picture PNG (default: OUTPUT with .coverage.png)")
    p.add_argument("--dist-coeffs", type=int, choices=[4, 5, 8], default=5,
                   help="distortion model: k1 k2 p1 p2 [k3] or rational (default 5)")
    p.add_argument("--drop-outliers", action="store_true", help="solve again without views whose error exceeds 3x the median")
    add_json_flag(p)
    p.set_defaults(func=_calibrate_intrinsics)
    p = csub.add_parser("hand-eye", help="camera pose in the robot base (fixed camera, board on the tool); writes cam_T_g into the cell")
    p.add_argument("images", nargs="+", help="board images, one per robot pose")
    p.add_argument("--cell", required=True, help="cell file: its camera is used; robot.base_T_cam and cam_T_g are written into it")
    p.add_argument("--poses", required=True, help="robot poses base_T_tcp per image (.csv: x,y,z mm + rx,ry,rz deg, or m00..m33; .yaml)")
    p.add_argument("--board", required=True, help=board_help)
    add_json_flag(p)
    p.set_defaults(func=_calibrate_hand_eye)
