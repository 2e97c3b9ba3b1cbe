"""Issue 26: what the PLC reads is right on every result path, checked where the PLC reads it.

The real bundle and inspector (fixture ``led``), the CLI or the daemon with its Modbus server, and
the register map's own decoding as the robot's side: the correction for a part out of range, WORST_PIN
for a part whose pins cannot all be measured, PIN_OK / PIN_CHECKED for a pin excluded at set-up, and
the correction's three angles applied the way a robot applies them.
"""

import asyncio
import json
import shutil
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
from daemon_support import port_of, running, write_config

from service.bundle.archive import read_bundle
from service.core import transforms as T
from service.daemon.app import default_inspector_factory
from service.modbus.handshake import RegisterImage
from service.modbus.plc_sim import run_plc_sim
from service.vision.pipeline import correction_angles_deg, planar_correction, tcp_correction
from service.vision.result import WORST_PIN_UNMEASURED, InspectionResult, PinVerdict, ResultCode, worst_pin


def _cli(*args) -> dict:
    out = subprocess.run([sys.executable, "-m", "service.cli", *args], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def test_a_part_out_of_range_publishes_the_tcp_correction_with_the_figures(led, tmp_path):
    """Case 1: the in-hand offset must not reach DX_MM; the correction does (the sign of an accepted part's)."""
    subprocess.run([sys.executable, "-m", "setup_tools.cli", "simulate", "led5mm", "--frames", "4", "--out",
                    str(tmp_path / "set"), "--seed", "5", "--dx-mm", "4.5", "--dy-mm", "0.3", "--bent-fraction", "0"],
                   check=True, capture_output=True, timeout=600)
    bundle = read_bundle(led / "led5mm.pinb")
    tcp_T_g = bundle.manifest["grasp"]["tcp_T_g"]
    tcp_T_g = np.eye(4) if tcp_T_g is None else np.asarray(tcp_T_g, np.float64)
    nominal = np.asarray(bundle.manifest["grasp"]["g_T_obj"], np.float64)
    rows = _cli("inspect", str(led / "led5mm.pinb"), str(tmp_path / "set"), "--json")["results"]
    out_of_range = 0
    for row in rows:
        truth = json.loads((tmp_path / "set" / (row["image"].rsplit("/", 1)[1][:-4] + ".json")).read_text())
        want = planar_correction(nominal, np.asarray(truth["g_T_obj"], np.float64), tcp_T_g)
        got = (row["correction_dx_mm"], row["correction_dy_mm"], row["correction_dtheta_deg"])
        assert got == pytest.approx(want, abs=0.15), row["message"]
        if row["code_name"] == "pose_out_of_range":
            out_of_range += 1
            dx = truth["in_hand"]["dx_mm"]
            assert f"dx {dx:+.2f}"[:-1] in row["message"] and "outside ±" in row["message"], row["message"]
    assert out_of_range >= 1, [r["code_name"] for r in rows]


def _one_straight_frame(led, folder):
    folder.mkdir()
    k = next(i for i in range(6) if not json.loads((led / "set" / f"frame_{i:04d}.json").read_text())["any_bent"])
    shutil.copy(led / "set" / f"frame_{k:04d}.png", folder / "frame_0000.png")
    return folder


def _cycle_over_modbus(led, tmp_path, change) -> dict:
    cfg = write_config(tmp_path, {
        "recipes": [{"number": 1, "bundle": str(led / "led5mm.pinb")}], "startup_recipe": 1,
        "camera": {"source": "replay", "path": str(_one_straight_frame(led, tmp_path / "set"))},
        "timeouts": {"grab_s": 2, "inspect_s": 10, "recipe_load_s": 60}}, frames=None)

    def factory(bundle):
        inspector = default_inspector_factory(bundle)
        change(inspector)
        return inspector

    async def main():
        async with running(cfg, inspector_factory=factory) as d:
            return await run_plc_sim("127.0.0.1", port_of(d), cycles=1, timeout_s=20)

    out = asyncio.run(main())
    assert out["ok"], out
    return out["cycles"][0]


def test_a_pin_excluded_at_set_up_reads_not_checked_and_not_ok(led, tmp_path):
    """Case 3: PIN_OK 1 means checked and straight; PIN_CHECKED tells "not inspected" apart."""
    def exclude_pin_0(inspector):
        inspector.pins[0] = replace(inspector.pins[0], inspect=False)

    c = _cycle_over_modbus(led, tmp_path, exclude_pin_0)
    others = [p["index"] for p in read_bundle(led / "led5mm.pinb").manifest["pins"]][1:]
    assert c["code_name"] == "accept"
    assert c["pins_checked"] == others and c["pins_ok"] == others  # the first pin: neither checked nor ok
    assert 0 < c["worst_pin_score"] < 1


def test_worst_pin_reads_the_sentinel_when_the_accept_limit_is_not_positive(led, tmp_path):
    """Case 2: a guard band past the limit made WORST_PIN ~1e9 (or left bad pins out): now the sentinel."""
    def guard_past_the_limit(inspector):
        inspector.guard_band_mm = max(p.limit_mm for p in inspector.pins) + 0.01

    c = _cycle_over_modbus(led, tmp_path, guard_past_the_limit)
    assert c["code_name"] == "pin_defect" and c["worst_pin_score"] == WORST_PIN_UNMEASURED


def test_worst_pin_is_the_sentinel_when_a_checked_pin_is_unobservable():
    pins = (PinVerdict(0, ok=True, tip_deviation_mm=0.01, limit_mm=0.2), PinVerdict(1, ok=False, observable=False, limit_mm=0.2),
            PinVerdict(2, ok=True, observable=False, checked=False, limit_mm=0.2))
    assert worst_pin(pins, 0.05) == WORST_PIN_UNMEASURED
    assert worst_pin(pins[:1] + pins[2:], 0.05) == pytest.approx(0.01 / 0.15)  # the excluded pin does not count


def _rot(axis: str, deg: float) -> np.ndarray:
    return {"x": T.rot_x, "y": T.rot_y, "z": T.rot_z}[axis](np.radians(deg))


def test_a_robot_applying_the_published_correction_puts_the_pins_in_the_holes():
    """Case 6: the six published numbers (DX, DY, DZ, DTHETA, TILT_RY, TILT_RX, as float32 registers) applied as
    ``Trans(dx, dy, dz) @ Rot_z(dθ) @ Rot_y(ry) @ Rot_x(rx)`` bring every tip where the reference grasp puts it."""
    rng = np.random.default_rng(7)
    tips_obj = np.c_[rng.uniform(-5, 5, (4, 3)) + (0, 0, 12), np.ones(4)].T  # (4, N) homogeneous, object frame
    tcp_T_g = T.translation(0, 0, 145) @ _rot("x", 180) @ _rot("z", 30)
    g_T_ref = T.translation(0, 0, 8) @ _rot("x", 90)
    base_T_tcp_ins = T.translation(400, -120, 80) @ _rot("z", -60)
    holes = base_T_tcp_ins @ tcp_T_g @ g_T_ref @ tips_obj
    for tilt_x, tilt_y, turn in ((0.0, 0.0, 7.0), (4.0, -3.0, 9.0), (-6.0, 5.0, -12.0)):
        g_T_cur = T.translation(1.2, -0.7, 0) @ _rot("z", turn) @ _rot("x", tilt_x) @ _rot("y", tilt_y) @ g_T_ref
        c = tcp_correction(g_T_ref, g_T_cur, tcp_T_g)
        rx, ry, dth = correction_angles_deg(c)
        image = RegisterImage(on_command=lambda *a: None)
        image.publish_result(InspectionResult(ResultCode.ACCEPT, correction_dx_mm=c[0, 3], correction_dy_mm=c[1, 3],
                                              correction_dz_mm=c[2, 3], correction_dtheta_deg=dth, correction_rx_deg=rx,
                                              correction_ry_deg=ry), tag=1, cycle_ms=1)
        dx, dy, dz, dtheta, ry_, rx_ = (image.get(n) for n in ("DX_MM", "DY_MM", "DZ_MM", "DTHETA_DEG", "TILT_RY_DEG", "TILT_RX_DEG"))
        move = T.translation(dx, dy, dz) @ _rot("z", dtheta) @ _rot("y", ry_) @ _rot("x", rx_)
        tips = base_T_tcp_ins @ move @ tcp_T_g @ g_T_cur @ tips_obj
        assert np.abs(tips - holes)[:3].max() < 0.002, (tilt_x, tilt_y, turn)  # float32 registers
        if tilt_x == tilt_y == 0:
            assert (rx, ry, dz) == pytest.approx((0, 0, 0), abs=1e-9)  # one view: the planar correction alone
