"""Cell calibration on rendered board images: intrinsics, hand-eye, the cell file, and every bad input."""

import json

import cv2
import numpy as np
import pytest
import yaml

from service.core import transforms as T
from service.core.camera_model import CameraModel
from service.core.errors import UserError
from setup_tools.calibration.board import BoardDetector, detect_images, parse_board_spec, read_gray
from setup_tools.calibration.cell_file import merge_camera, write_hand_eye
from setup_tools.calibration.hand_eye import calibrate_hand_eye, check_rotations, match_poses, read_robot_poses
from setup_tools.calibration.intrinsics import calibrate_intrinsics
from setup_tools.calibration.synthetic import DEFAULT_BASE_T_CAM, DEFAULT_TCP_T_BOARD, render_board, write_capture
from setup_tools.cell.description import load_cell
from setup_tools.cli import main

BOARD = "charuco:squares=11x8,square_mm=8,marker_mm=6,dict=DICT_5X5_100"
TRUE_CAMERA = CameraModel.from_dict(
    {"width": 1920, "height": 1080, "fx": 1733.0, "fy": 1733.0, "cx": 962.0, "cy": 537.0, "dist": [-0.08, 0.1, 0.0005, -0.0003, 0.0]}
)
VIEWS = 9


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    folder = tmp_path_factory.mktemp("capture")
    truth = write_capture(folder, TRUE_CAMERA, parse_board_spec(BOARD), VIEWS, rng=np.random.default_rng(7), supersample=3)
    detections, size = detect_images(truth["images"], parse_board_spec(BOARD))
    return {**truth, "detections": detections, "size": size, "names": [p.name for p in truth["images"]]}


def _angle_deg(a_T_b):
    return float(np.degrees(np.linalg.norm(cv2.Rodrigues(a_T_b[:3, :3])[0])))


def _max_distortion_difference_px(a: CameraModel, b: CameraModel) -> float:
    """Largest disagreement of two cameras' distortion over the inner 80 % of the image, px (same ideal rays)."""
    u, v = np.meshgrid(np.linspace(0.1, 0.9, 33) * a.width, np.linspace(0.1, 0.9, 19) * a.height)
    rays = np.linalg.solve(a.K, np.stack([u.ravel(), v.ravel(), np.ones(u.size)])).T
    return float(np.abs(a.project(rays) - b.project(np.linalg.solve(b.K, a.K @ rays.T).T)).max())


def test_rendered_corners_land_on_the_projected_board_corners(capture):
    board = parse_board_spec(BOARD)
    for det, cam_T_board in zip(capture["detections"][:3], capture["cam_T_board"]):
        assert det is not None and len(det.ids) == board.corner_count
        truth = TRUE_CAMERA.project(T.apply(cam_T_board, board.object_points()[det.ids]))
        err = np.linalg.norm(det.pixels - truth, axis=1)
        assert np.sqrt(np.mean(err**2)) < 0.08 and err.max() < 0.3


def test_intrinsics_recover_the_simulated_camera(capture):
    r = calibrate_intrinsics(capture["detections"], capture["names"], parse_board_spec(BOARD), capture["size"])
    K = r.camera.K
    assert abs(K[0, 0] / 1733.0 - 1) < 0.002 and abs(K[1, 1] / 1733.0 - 1) < 0.002
    assert abs(K[0, 2] - 962.0) < 1.5 and abs(K[1, 2] - 537.0) < 1.5
    assert _max_distortion_difference_px(TRUE_CAMERA, r.camera) < 0.3
    assert r.rms_px < 0.1 and not r.outliers and all(v.used for v in r.views)
    assert set(r.std_px) == {"fx", "fy", "cx", "cy"}


def test_a_disturbed_view_is_flagged_and_can_be_dropped(capture):
    dets = list(capture["detections"])
    bad = dets[4]
    shaken = bad.pixels + np.random.default_rng(1).normal(0, 1.0, bad.pixels.shape)
    dets[4] = type(bad)(bad.ids, shaken)
    board = parse_board_spec(BOARD)
    r = calibrate_intrinsics(dets, capture["names"], board, capture["size"])
    assert r.outliers == [capture["names"][4]] and r.views[4].used
    r2 = calibrate_intrinsics(dets, capture["names"], board, capture["size"], drop_outliers=True)
    assert not r2.views[4].used and r2.views[4].outlier and r2.rms_px < r.rms_px
    assert r2.views[4].rms_px == pytest.approx(r.views[4].rms_px) and capture["names"][4] not in r2.cam_T_board


def test_too_few_views_and_missing_boards_name_the_images(capture):
    board = parse_board_spec(BOARD)
    dets = capture["detections"][:4] + [None, None]
    names = capture["names"][:4] + ["blank_a.png", "blank_b.png"]
    with pytest.raises(UserError, match=r"only 4 usable board view\(s\), need >= 6.*blank_a.png, blank_b.png.*tilt the board") as e:
        calibrate_intrinsics(dets, names, board, capture["size"])
    assert "\n" not in str(e.value)


def test_hand_eye_needs_enough_poses_with_the_board_in_view(capture):
    dets = capture["detections"][:3] + [None]
    with pytest.raises(UserError, match=r"only 3 robot pose\(s\) with the board in view, need >= 5.*board not found in blank.png"):
        calibrate_hand_eye(TRUE_CAMERA, parse_board_spec(BOARD), dets, capture["base_T_tcp"][:4], capture["names"][:3] + ["blank.png"])


@pytest.mark.parametrize(
    "text, message",
    [
        ("robot: {tcp_T_g: [[2,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}\n", "robot.tcp_T_g: not a rigid transform"),
        ("robot: {base_T_cam: [[1,0,0]]}\n", "robot.base_T_cam: expected a 4x4 matrix"),
        ("inspection_poses: [{name: a, view: {}, base_T_tcp: [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,1,1]]}]\n",
         "inspection_poses[0].base_T_tcp: not a rigid"),
        ("camera: {rms_px: -1}\n", "camera.rms_px: must be >= 0"),
    ],
)
def test_cell_robot_keys_are_validated(tmp_path, text, message):
    (tmp_path / "cell.yaml").write_text(text)
    with pytest.raises(UserError) as e:
        load_cell(tmp_path / "cell.yaml")
    assert message in str(e.value) and "\n" not in str(e.value)


def test_hand_eye_recovers_the_camera_pose(capture):
    board = parse_board_spec(BOARD)
    cam = calibrate_intrinsics(capture["detections"], capture["names"], board, capture["size"]).camera
    r = calibrate_hand_eye(cam, board, capture["detections"], capture["base_T_tcp"], capture["names"])
    err = T.invert(DEFAULT_BASE_T_CAM) @ r.base_T_cam
    assert np.linalg.norm(err[:3, 3]) < 0.2 and _angle_deg(err) < 0.05
    assert _angle_deg(T.invert(DEFAULT_TCP_T_BOARD) @ r.tcp_T_board) < 0.05
    assert r.methods["refined"] <= min(v for k, v in r.methods.items() if k != "refined") + 1e-9
    assert {"tsai", "park", "horaud", "andreff", "daniilidis", "shah", "li"} < set(r.methods)
    assert all(p.rms_px < 0.2 for p in r.residuals)


def test_robot_motions_about_one_axis_are_refused(capture):
    start = capture["base_T_tcp"][0]
    turns = [start @ T.translation(5.0 * k, 0, 0) @ T.rot_z(np.radians(12.0 * k)) for k in range(VIEWS)]
    with pytest.raises(UserError, match="about one axis.*two different axes"):
        check_rotations(turns)
    with pytest.raises(UserError, match="barely rotate"):
        check_rotations([start @ T.translation(5.0 * k, 0, 0) for k in range(VIEWS)])
    with pytest.raises(UserError, match="about one axis"):
        calibrate_hand_eye(TRUE_CAMERA, parse_board_spec(BOARD), capture["detections"], turns, capture["names"])


def test_robot_pose_files_in_every_format_agree(tmp_path):
    m = T.translation(400.0, -20.0, 250.0) @ T.rotation((1.0, 2.0, 3.0), np.radians(40.0))
    rv = np.degrees(cv2.Rodrigues(m[:3, :3])[0].ravel())
    (tmp_path / "a.csv").write_text("x,y,z,rx,ry,rz\n" + ",".join(map(str, [*m[:3, 3], *rv])) + "\n")
    (tmp_path / "b.csv").write_text("image,x_m,y_m,z_m,rx_rad,ry_rad,rz_rad\n"
                                    "v.png," + ",".join(map(str, [*m[:3, 3] / 1000, *np.radians(rv)])) + "\n")
    (tmp_path / "c.csv").write_text(",".join(f"m{i}{j}" for i in range(4) for j in range(4)) + "\n" + ",".join(map(str, m.ravel())) + "\n")
    (tmp_path / "d.yaml").write_text(yaml.safe_dump({"poses": [{"image": "v.png", "base_T_tcp": m.tolist()}]}))
    for name in ("a.csv", "b.csv", "c.csv", "d.yaml"):
        (pose,) = read_robot_poses(tmp_path / name)
        np.testing.assert_allclose(pose.base_T_tcp, m, atol=1e-9)
    assert read_robot_poses(tmp_path / "b.csv")[0].image == "v.png"


@pytest.mark.parametrize(
    "text, message",
    [
        ("x,y,z,rx,ry,rz\n1,2,3,4,5,fast\n", "poses.csv:2: rz: expected a number, got 'fast'"),
        ("x,y,z,rx,ry\n1,2,3,4,5\n", "poses.csv:2: no column 'rz'"),
        ("x,y,z,rx,ry,rz\n1,2,3\n", "poses.csv:2: 3 values, the header has 6 columns"),
        ("x,y,z,rx,ry,rz\n", "expected a header row and one row per pose"),
    ],
)
def test_bad_pose_files_are_one_line_errors(tmp_path, text, message):
    (tmp_path / "poses.csv").write_text(text)
    with pytest.raises(UserError) as e:
        read_robot_poses(tmp_path / "poses.csv")
    assert message in str(e.value) and "\n" not in str(e.value)


def test_poses_and_images_must_match(tmp_path):
    (tmp_path / "p.csv").write_text("x,y,z,rx,ry,rz\n" + "0,0,0,0,0,0\n" * 5)
    poses = read_robot_poses(tmp_path / "p.csv")
    with pytest.raises(UserError, match=r"5 robot pose\(s\) for 6 image\(s\): export one pose per image"):
        match_poses(poses, [f"v{i}.png" for i in range(6)], source="p.csv")
    (tmp_path / "n.csv").write_text("image,x,y,z,rx,ry,rz\na.png,0,0,0,0,0,0\nb.png,0,0,0,0,0,0\n")
    named = read_robot_poses(tmp_path / "n.csv")
    assert len(match_poses(named, ["dir/b.png", "a.png"], source="n.csv")) == 2
    with pytest.raises(UserError, match="no robot pose for 1 image.*c.png"):
        match_poses(named, ["a.png", "c.png"], source="n.csv")


@pytest.mark.parametrize(
    "spec, message",
    [
        ("charuco:squares=11x8,square_mm=8", "marker_mm: missing"),
        ("charuco:squares=11,square_mm=8,marker_mm=6", "squares: expected COLSxROWS"),
        ("charuco:squares=11x8,square_mm=8,marker_mm=9", "marker_mm: must be smaller than square_mm"),
        ("charuco:squares=11x8,square_mm=-8,marker_mm=6", "square_mm: must be > 0"),
        ("charuco:squares=11x8,square_mm=8,marker_mm=6,dict=DICT_9X9", "dict: expected one of"),
        ("charuco:squares=30x30,square_mm=8,marker_mm=6,dict=DICT_4X4_50", "DICT_4X4_50 has 50 markers, the board needs 450"),
        ("chessboard:inner=9x6,square_mm=20,marker_mm=5", "marker_mm: not a chessboard key"),
        ("chessboard:inner=9x6,size=20", "size: unknown key"),
        ("checker:inner=9x6,square_mm=20", "KIND charuco or chessboard"),
        ("chessboard:inner=9x6,square_mm", "'square_mm' is not key=value"),
    ],
)
def test_bad_board_specs_are_one_line_errors(spec, message):
    with pytest.raises(UserError) as e:
        parse_board_spec(spec)
    assert message in str(e.value) and spec in str(e.value) and "\n" not in str(e.value)


def test_board_spec_forms(tmp_path):
    b = parse_board_spec(BOARD)
    assert (b.cols, b.rows, b.square_mm, b.marker_mm, b.corner_count) == (11, 8, 8.0, 6.0, 70)
    assert parse_board_spec(b.describe()) == b
    (tmp_path / "board.yaml").write_text("board: {type: chessboard, inner: 9x6, square_mm: 20}\n")
    c = parse_board_spec(str(tmp_path / "board.yaml"))
    assert (c.kind, c.corner_grid, c.extent_mm) == ("chessboard", (9, 6), (200.0, 140.0))
    (tmp_path / "bad.yaml").write_text("board:\n  type: chessboard\n  inner: 9x6\n  square_mm: big\n")
    with pytest.raises(UserError, match=r"bad.yaml:4: board.square_mm: expected a number"):
        parse_board_spec(str(tmp_path / "bad.yaml"))


def test_chessboard_is_detected_in_order():
    board = parse_board_spec("chessboard:inner=9x6,square_mm=6")
    cam_T_board = T.translation(-30.0, -21.0, 150.0) @ T.rot_x(np.radians(15)) @ T.translation(0, 0, 0)
    img = render_board(TRUE_CAMERA, board, cam_T_board, supersample=2)
    det = BoardDetector(board).detect(img)
    truth = TRUE_CAMERA.project(T.apply(cam_T_board, board.object_points()))
    assert det is not None and np.abs(det.pixels - truth).max() < 0.2


def test_unreadable_and_blank_images(tmp_path, capture):
    (tmp_path / "junk.png").write_bytes(b"not a png")
    with pytest.raises(UserError, match="junk.png: cannot read image.*PNG"):
        read_gray(tmp_path / "junk.png")
    with pytest.raises(UserError, match="gone.png: cannot read image \\(file not found\\)"):
        read_gray(tmp_path / "gone.png")
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((1080, 1920), 128, np.uint8))
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.full((10, 20), 128, np.uint8))
    dets, size = detect_images([capture["images"][0], blank], parse_board_spec(BOARD))
    assert dets[0] is not None and dets[1] is None and size == (1920, 1080)
    with pytest.raises(UserError, match="small.png: image is 20x10, the others 1920x1080"):
        detect_images([capture["images"][0], small], parse_board_spec(BOARD))


def test_cell_file_gets_cam_T_g_atomically_and_keeps_other_keys(tmp_path):
    tcp_T_g = T.translation(0, 0, 120.0)
    base_T_tcp = T.translation(450.0, -20.0, 200.0) @ T.rot_x(0.3)
    cell = tmp_path / "cell.yaml"
    cell.write_text(yaml.safe_dump({
        "gripper": {"finger_width_mm": 9},
        "robot": {"tcp_T_g": tcp_T_g.tolist()},
        "inspection_poses": [
            {"name": "front", "view": {"azimuth_deg": 0}, "base_T_tcp": base_T_tcp.tolist()},
            {"name": "side", "view": {"azimuth_deg": 30}},
        ],
    }))
    written = write_hand_eye(cell, DEFAULT_BASE_T_CAM)
    loaded = load_cell(cell)
    expected = T.invert(DEFAULT_BASE_T_CAM) @ base_T_tcp @ tcp_T_g
    np.testing.assert_allclose(written["front"], expected, atol=1e-9)
    np.testing.assert_allclose(loaded.pose("front").cam_T_g, expected, atol=1e-6)
    np.testing.assert_allclose(loaded.base_T_cam, DEFAULT_BASE_T_CAM, atol=1e-6)
    assert loaded.gripper.finger_width_mm == 9 and loaded.pose("side").base_T_tcp is None
    assert [p.name for p in tmp_path.iterdir()] == ["cell.yaml"]  # no temporary file left behind
    merge_camera(cell, TRUE_CAMERA, rms_px=0.05)
    assert load_cell(cell).camera.K[0, 2] == 962.0 and load_cell(cell).pose("front").cam_T_g is not None

    del_tcp = yaml.safe_load(cell.read_text())
    del del_tcp["robot"]["tcp_T_g"]
    cell.write_text(yaml.safe_dump(del_tcp))
    before = cell.read_text()
    with pytest.raises(UserError, match="robot.tcp_T_g: missing"):
        write_hand_eye(cell, DEFAULT_BASE_T_CAM)
    assert cell.read_text() == before


def test_cli_calibrates_a_capture_into_the_cell(tmp_path, capture, capsys):
    cell = tmp_path / "cell.yaml"
    cell.write_text(yaml.safe_dump({
        "robot": {"tcp_T_g": T.translation(0, 0, 120.0).tolist()},
        "inspection_poses": [{"name": "front", "view": {}, "base_T_tcp": T.translation(450.0, -20.0, 200.0).tolist()}],
    }))
    images = [str(p) for p in capture["images"]]
    out = tmp_path / "camera.yaml"
    assert main(["calibrate", "intrinsics", *images, "--board", BOARD, "-o", str(out), "--cell", str(cell), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["ok"] and abs(report["camera"]["fx"] / 1733 - 1) < 0.002 and (tmp_path / "camera.coverage.png").exists()
    assert load_cell(out).camera.K[0, 0] == pytest.approx(report["camera"]["fx"])
    assert yaml.safe_load(out.read_text())["camera"]["rms_px"] == pytest.approx(report["rms_px"], abs=1e-4)
    assert main(["calibrate", "hand-eye", "--cell", str(cell), "--poses", str(capture["poses"]), *images, "--board", BOARD, "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["ok"] and list(report["cam_T_g"]) == ["front"] and len(report["residuals"]) == VIEWS
    err = T.invert(DEFAULT_BASE_T_CAM) @ np.array(report["base_T_cam"])
    assert np.linalg.norm(err[:3, 3]) < 0.2 and _angle_deg(err) < 0.05


@pytest.mark.parametrize(
    "args, message",
    [
        (["intrinsics", "--board", "charuco:squares=11x8,square_mm=8", "-o", "x.yaml", "a.png"], "marker_mm: missing"),
        (["intrinsics", "--board", BOARD, "-o", "x.yaml", "missing.png"], "missing.png: cannot read image"),
    ],
)
def test_cli_bad_input_exits_2_with_one_line(tmp_path, capsys, args, message):
    assert main(["calibrate", *args]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1


def test_cli_hand_eye_refuses_mismatched_counts(tmp_path, capture, capsys):
    cell = tmp_path / "cell.yaml"
    cell.write_text("{}\n")
    unnamed = tmp_path / "poses.csv"
    unnamed.write_text("".join(line.split(",", 1)[1] + "\n" for line in capture["poses"].read_text().splitlines()[:-1]))
    images = [str(p) for p in capture["images"]]
    assert main(["calibrate", "hand-eye", "--cell", str(cell), "--poses", str(unnamed), *images, "--board", BOARD]) == 2
    assert f"{VIEWS - 1} robot pose(s) for {VIEWS} image(s): export one pose per image" in capsys.readouterr().err
    chess = "chessboard:inner=8x6,square_mm=6"
    assert main(["calibrate", "hand-eye", "--cell", str(cell), "--poses", str(capture["poses"]), *images[:2], "--board", chess]) == 2
    assert "cannot tell the board's orientation" in capsys.readouterr().err
