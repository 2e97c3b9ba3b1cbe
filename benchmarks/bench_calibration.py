"""Cell calibration accuracy on rendered board images: intrinsics and hand-eye against the simulation's truth.

Goals (issue 10), 15 views at the default cell (1920x1080, f = 1733 px, board ~150 mm away):
focal error <= 0.1 %, hand-eye translation <= 0.1 mm, rotation <= 0.02 deg.
Usage: python benchmarks/bench_calibration.py [--views 15] [--seeds 5] [--noise 2] [--blur 0.8] [--json]
Prints one line per seed, the medians, and what a calibration error does to the reported correction.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time

import cv2
import numpy as np
from scipy.optimize import least_squares

from service.core import transforms as T
from service.core.camera_model import CameraModel
from setup_tools.calibration.board import detect_images, parse_board_spec
from setup_tools.calibration.hand_eye import calibrate_hand_eye
from setup_tools.calibration.intrinsics import calibrate_intrinsics
from setup_tools.calibration.synthetic import DEFAULT_BASE_T_CAM, DEFAULT_TCP_T_BOARD, write_capture
from setup_tools.cell.description import view_pose
from setup_tools.sim.sensor import Disturbance

BOARD = "charuco:squares=11x8,square_mm=8,marker_mm=6,dict=DICT_5X5_100"
# The paper's camera with a moderate lens distortion and an off-centre principal point.
TRUE_CAMERA = CameraModel.from_dict(
    {"width": 1920, "height": 1080, "fx": 1733.0, "fy": 1733.0, "cx": 962.3, "cy": 536.8, "dist": [-0.08, 0.1, 0.0005, -0.0003, 0.0]}
)
TCP_T_G = T.translation(0.0, 0.0, 120.0)  # grasp frame 120 mm beyond the flange
CAM_T_G = view_pose(0.0, 0.0)  # the inspection pose: front view, 150 mm
SLIP = (2.5, 2.5, 10.0)  # in-hand offset for the correction figures: dx, dy mm, dtheta deg
# Model points of a part in the grasp frame: a 10 x 10 mm grid in the grasp plane and 3 mm in front of / behind it.
PART_G = np.array([[x, y, z] for x in np.linspace(-5, 5, 5) for y in np.linspace(-5, 5, 5) for z in (-3.0, 0.0, 3.0)])


def angle_deg(a_T_b: np.ndarray) -> float:
    return float(np.degrees(np.linalg.norm(cv2.Rodrigues(a_T_b[:3, :3])[0])))


def distortion_error_px(truth: CameraModel, est: CameraModel, *, inner: float) -> float:
    """Largest disagreement of the two lens distortions over the central ``inner`` share of the image, px."""
    lo, hi = (1 - inner) / 2, (1 + inner) / 2
    u, v = np.meshgrid(np.linspace(lo, hi, 41) * (truth.width - 1), np.linspace(lo, hi, 23) * (truth.height - 1))
    rays = np.linalg.solve(truth.K, np.stack([u.ravel(), v.ravel(), np.ones(u.size)])).T
    return float(np.abs(truth.project(rays) - est.project(np.linalg.solve(est.K, truth.K @ rays.T).T)).max())


def measured_slip(camera: CameraModel, cam_T_g: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """(dx mm, dy mm, dtheta deg) that the device's model (camera, cam_T_g) fits to the part's pixels."""
    def residual(x):
        g_T_obj = T.in_hand_offset(x[0], x[1], np.radians(x[2]))
        return (camera.project(T.apply(cam_T_g @ g_T_obj, PART_G)) - pixels).ravel()

    return least_squares(residual, np.zeros(3), xtol=1e-12, ftol=1e-12).x


def correction_error(camera: CameraModel, cam_T_g: np.ndarray) -> dict:
    """Error of the reported slip (dx, dy mm; dtheta deg) when the world is TRUE_CAMERA / CAM_T_G.

    ``nominal``: against the nominal grasp (absolute error at SLIP); ``taught``:
    against a reference taught through the same camera at zero slip (the error
    of the difference SLIP - 0).
    """
    def seen(slip):
        g_T_obj = T.in_hand_offset(slip[0], slip[1], np.radians(slip[2]))
        return TRUE_CAMERA.project(T.apply(CAM_T_G @ g_T_obj, PART_G))

    at_slip = measured_slip(camera, cam_T_g, seen(SLIP)) - SLIP
    at_ref = measured_slip(camera, cam_T_g, seen((0.0, 0.0, 0.0)))
    return {"nominal": at_slip.tolist(), "taught": (at_slip - at_ref).tolist()}


def run_seed(seed: int, args) -> dict:
    board = parse_board_spec(BOARD)
    disturbance = Disturbance(noise_sigma=args.noise, blur_sigma_px=args.blur)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        truth = write_capture(tmp, TRUE_CAMERA, board, args.views, rng=np.random.default_rng(seed), disturbance=disturbance)
        t_render = time.perf_counter() - t0
        names = [p.name for p in truth["images"]]
        t0 = time.perf_counter()
        detections, size = detect_images(truth["images"], board)
        intr = calibrate_intrinsics(detections, names, board, size)
        t_intr = time.perf_counter() - t0
    base_T_tcp = truth["base_T_tcp"]
    if args.robot_noise_mm > 0 or args.robot_noise_deg > 0:
        from setup_tools.calibration.synthetic import robot_poses

        base_T_tcp = robot_poses(truth["cam_T_board"], base_T_cam=DEFAULT_BASE_T_CAM, tcp_T_board=DEFAULT_TCP_T_BOARD,
                                 noise_mm=args.robot_noise_mm, noise_deg=args.robot_noise_deg, rng=np.random.default_rng(seed + 1000))
    t0 = time.perf_counter()
    he = calibrate_hand_eye(intr.camera, board, detections, base_T_tcp, names)
    t_he = time.perf_counter() - t0
    cam = intr.camera
    err = T.invert(DEFAULT_BASE_T_CAM) @ he.base_T_cam
    # the inspection pose as the cell file gets it: the robot holds the grasp at CAM_T_G of the true camera
    base_T_tcp_insp = DEFAULT_BASE_T_CAM @ CAM_T_G @ T.invert(TCP_T_G)
    cam_T_g = T.invert(he.base_T_cam) @ base_T_tcp_insp @ TCP_T_G
    g_err = T.invert(CAM_T_G) @ cam_T_g
    return {
        "seed": seed,
        "rms_px": intr.rms_px,
        "fx_pct": (cam.K[0, 0] / TRUE_CAMERA.K[0, 0] - 1) * 100,
        "fy_pct": (cam.K[1, 1] / TRUE_CAMERA.K[1, 1] - 1) * 100,
        "cx_px": cam.K[0, 2] - TRUE_CAMERA.K[0, 2],
        "cy_px": cam.K[1, 2] - TRUE_CAMERA.K[1, 2],
        "dist_px_inner80": distortion_error_px(TRUE_CAMERA, cam, inner=0.8),
        "dist_px_full": distortion_error_px(TRUE_CAMERA, cam, inner=1.0),
        "he_rot_deg": angle_deg(err),
        "he_trans_mm": float(np.linalg.norm(he.base_T_cam[:3, 3] - DEFAULT_BASE_T_CAM[:3, 3])),
        "he_rms_px": he.rms_px,
        "he_start": he.start,
        "cam_T_g_rot_deg": angle_deg(g_err),
        "cam_T_g_trans_mm": float(np.linalg.norm(cam_T_g[:3, 3] - CAM_T_G[:3, 3])),
        "correction": correction_error(cam, cam_T_g),
        "seconds": {"render": t_render, "intrinsics": t_intr, "hand_eye": t_he},
    }


def sensitivity() -> list[dict]:
    """What single calibration errors do to the reported correction at SLIP (150 mm, front view)."""
    K = TRUE_CAMERA.K
    cases = [
        ("focal +0.1 %", TRUE_CAMERA.to_dict() | {"fx": K[0, 0] * 1.001, "fy": K[1, 1] * 1.001}, np.eye(4)),
        ("principal point +1 px (u)", TRUE_CAMERA.to_dict() | {"cx": K[0, 2] + 1.0}, np.eye(4)),
        ("camera tilt 0.05 deg (about cam x)", TRUE_CAMERA.to_dict(), T.rot_x(np.radians(0.05))),
        ("camera roll 0.05 deg (about optical axis)", TRUE_CAMERA.to_dict(), T.rot_z(np.radians(0.05))),
        ("camera shift 0.1 mm (cam x)", TRUE_CAMERA.to_dict(), T.translation(0.1, 0.0, 0.0)),
        ("camera shift 0.1 mm (along optical axis)", TRUE_CAMERA.to_dict(), T.translation(0.0, 0.0, 0.1)),
    ]
    out = []
    for name, cam, delta in cases:
        e = correction_error(CameraModel.from_dict(cam), delta @ CAM_T_G)
        out.append({"error": name, **e})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=15)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--noise", type=float, default=2.0, help="sensor noise sigma, 8-bit grey levels")
    ap.add_argument("--blur", type=float, default=0.8, help="blur sigma, px")
    ap.add_argument("--robot-noise-mm", type=float, default=0.0, help="error of the robot's reported poses, mm per axis")
    ap.add_argument("--robot-noise-deg", type=float, default=0.0, help="error of the robot's reported poses, deg per axis")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    rows = []
    for seed in range(args.seeds):
        r = run_seed(seed, args)
        rows.append(r)
        if not args.json:
            c = r["correction"]
            print(
                f"seed {seed}: fx {r['fx_pct']:+.4f} % fy {r['fy_pct']:+.4f} % cx {r['cx_px']:+.3f} cy {r['cy_px']:+.3f} px "
                f"dist {r['dist_px_inner80']:.3f}/{r['dist_px_full']:.3f} px | "
                f"hand-eye {r['he_trans_mm']:.4f} mm {r['he_rot_deg']:.4f} deg "
                f"(from {r['he_start']}) | cam_T_g {r['cam_T_g_trans_mm']:.4f} mm {r['cam_T_g_rot_deg']:.4f} deg | "
                f"correction dx dy dth nominal {np.round(c['nominal'], 4).tolist()} taught {np.round(c['taught'], 4).tolist()} | "
                f"{r['seconds']['render']:.1f}+{r['seconds']['intrinsics']:.1f}+{r['seconds']['hand_eye']:.2f} s", flush=True,
            )
    keys = ["fx_pct", "fy_pct", "cx_px", "cy_px", "dist_px_inner80", "dist_px_full",
            "he_trans_mm", "he_rot_deg", "cam_T_g_trans_mm", "cam_T_g_rot_deg"]
    med = {k: statistics.median(abs(r[k]) for r in rows) for k in keys}
    worst = {k: max(abs(r[k]) for r in rows) for k in keys}
    corr = {m: [statistics.median(abs(r["correction"][m][i]) for r in rows) for i in range(3)] for m in ("nominal", "taught")}
    sens = sensitivity()
    if args.json:
        print(json.dumps({"seeds": rows, "median_abs": med, "max_abs": worst, "correction_median_abs": corr, "sensitivity": sens}))
        return
    print(f"\n{args.views} views, noise {args.noise:g}, blur {args.blur:g} px, {args.seeds} seeds: median |error| (max)")
    print("| focal fx / fy (%) | cx / cy (px) | distortion, inner 80 % / full image (px) "
          "| hand-eye translation (mm) | hand-eye rotation (deg) | cam_T_g translation (mm) / rotation (deg) |")
    print("|---|---|---|---|---|---|")
    print(
        f"| {med['fx_pct']:.4f} / {med['fy_pct']:.4f} ({max(worst['fx_pct'], worst['fy_pct']):.4f}) "
        f"| {med['cx_px']:.3f} / {med['cy_px']:.3f} ({max(worst['cx_px'], worst['cy_px']):.3f}) "
        f"| {med['dist_px_inner80']:.3f} / {med['dist_px_full']:.3f} ({worst['dist_px_full']:.3f}) "
        f"| {med['he_trans_mm']:.4f} ({worst['he_trans_mm']:.4f}) | {med['he_rot_deg']:.4f} ({worst['he_rot_deg']:.4f}) "
        f"| {med['cam_T_g_trans_mm']:.4f} / {med['cam_T_g_rot_deg']:.4f} |"
    )
    print(f"resulting correction error at slip {SLIP}: nominal reference dx dy dth {np.round(corr['nominal'], 4).tolist()}, "
          f"taught reference {np.round(corr['taught'], 4).tolist()} (mm, mm, deg; median |error|)")
    print(f"\nEffect of one calibration error on the correction at slip dx {SLIP[0]} mm, dy {SLIP[1]} mm, "
          f"dtheta {SLIP[2]} deg (front view, 150 mm):")
    print("| calibration error | dx / dy / dtheta vs nominal grasp (mm, mm, deg) | vs taught reference |")
    print("|---|---|---|")
    for s in sens:
        n, t = s["nominal"], s["taught"]
        print(f"| {s['error']} | {n[0]:+.4f} / {n[1]:+.4f} / {n[2]:+.4f} | {t[0]:+.4f} / {t[1]:+.4f} / {t[2]:+.4f} |")


if __name__ == "__main__":
    main()
