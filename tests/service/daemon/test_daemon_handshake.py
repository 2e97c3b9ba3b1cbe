"""The daemon end to end over Modbus TCP on loopback: real server, real pymodbus client, plc-sim.

Inspection is scripted (``daemon_support.ScriptedInspector``); everything else is
the production code path: config loader, replay camera, register image,
pymodbus server, state folder.
"""

import asyncio
import json

import numpy as np
import pytest
from bundle_support import make_bundle
from daemon_support import factory, port_of, running, wait_until, write_config, write_frames

from service.daemon.cycle import Cycle
from service.modbus.client import PlcClient
from service.modbus.plc_sim import run_plc_sim
from service.modbus.registers import Control, ErrorCode, Status
from service.vision.result import InspectionResult, ResultCode


def _recipes(tmp_path, *numbers):
    out = []
    for n in numbers:
        out.append({"number": n, "bundle": str(make_bundle(tmp_path / f"part{n}.pinb", part_id=f"part{n}"))})
    return out


def test_no_recipe_is_a_no_recipe_reject_through_the_full_handshake(tmp_path):
    cfg = write_config(tmp_path)

    async def main():
        async with running(cfg, inspector_factory=factory()) as d:
            out = await run_plc_sim("127.0.0.1", port_of(d), cycles=3)
            async with PlcClient("127.0.0.1", port_of(d)) as plc:
                block = await plc.device_block()
        return out, block

    out, block = asyncio.run(main())
    assert out["ok"], out
    assert [c["result_code"] for c in out["cycles"]] == [6, 6, 6]
    assert [c["tag"] for c in out["cycles"]] == [1, 2, 3]
    assert not any(c["accept"] for c in out["cycles"])
    assert block["RESULT_ID"] == 3 and block["ERROR_CODE"] == ErrorCode.NO_RECIPE
    assert Status(block["STATUS"]) & Status.ERROR


def test_recipe_load_and_accepted_cycles_carry_the_inspection_values(tmp_path):
    cfg = write_config(tmp_path, {"recipes": _recipes(tmp_path, 1, 2)}, frames=(10, 250, 30))
    make = factory()

    async def main():
        async with running(cfg, inspector_factory=make) as d:
            out = await run_plc_sim("127.0.0.1", port_of(d), cycles=4, recipe=2)
            return out, d.recipe.bundle.part_id

    out, part = asyncio.run(main())
    assert out["ok"], out
    assert out["recipe_load"] == {"recipe": 2, "loaded": True, "active_recipe": 2, "error_code": 0, "error_name": "none"}
    assert part == "part2"
    c = out["cycles"]
    assert [x["code_name"] for x in c] == ["accept", "pin_defect", "accept", "accept"]  # replay loops
    assert [x["accept"] for x in c] == [True, False, True, True]
    assert c[0]["dx_mm"] == pytest.approx(0.10, abs=1e-6) and c[1]["dx_mm"] == pytest.approx(2.50, abs=1e-6)
    assert c[0]["dy_mm"] == -0.5 and c[0]["dtheta_deg"] == 1.25
    assert c[0]["match_score"] == pytest.approx(0.9) and c[1]["worst_pin_score"] == pytest.approx(0.2)
    assert c[0]["pins_ok"] == [0, 1, 2, 3] and c[1]["pins_ok"] == [0, 1, 3] and c[1]["failed_pin_count"] == 1
    assert [x["result_id"] for x in c] == [1, 2, 3, 4]
    assert len(make.made) == 1


def test_scaled_integer_copies_agree_with_the_floats(tmp_path):
    cfg = write_config(tmp_path, {"recipes": _recipes(tmp_path, 1), "startup_recipe": 1}, frames=(123,))

    async def main():
        async with running(cfg, inspector_factory=factory()) as d:
            await run_plc_sim("127.0.0.1", port_of(d), cycles=1)
            async with PlcClient("127.0.0.1", port_of(d)) as plc:
                return await plc.device_block()

    b = asyncio.run(main())
    assert b["ACTIVE_RECIPE"] == 1
    assert b["DX_MM"] == pytest.approx(1.23, abs=1e-6)
    assert b["DX_I16"] == pytest.approx(1.23) and b["DX_I32"] == pytest.approx(1.23)
    assert b["DY_I16"] == pytest.approx(-0.5) and b["DTHETA_I32"] == pytest.approx(1.25)
    assert b["ACQ_ID"] == 1


@pytest.mark.parametrize(
    "recipe, bundle_problem, code",
    [(9, None, ErrorCode.RECIPE_UNKNOWN), (2, "missing", ErrorCode.BUNDLE_INVALID), (2, "corrupt", ErrorCode.BUNDLE_INVALID)],
)
def test_a_failed_recipe_load_keeps_the_previous_recipe(tmp_path, recipe, bundle_problem, code):
    recipes = _recipes(tmp_path, 1)
    bad = tmp_path / "bad.pinb"
    if bundle_problem == "corrupt":
        make_bundle(bad)
        data = bytearray(bad.read_bytes())
        data[len(data) // 3] ^= 0xFF
        bad.write_bytes(bytes(data))
    recipes.append({"number": 2, "bundle": str(bad)})
    cfg = write_config(tmp_path, {"recipes": recipes, "startup_recipe": 1})

    async def main():
        async with running(cfg, inspector_factory=factory()) as d:
            load = await run_plc_sim("127.0.0.1", port_of(d), cycles=1, recipe=recipe)
            async with PlcClient("127.0.0.1", port_of(d)) as plc:
                return load, await plc.device_block()

    out, block = asyncio.run(main())
    assert not out["ok"] and out["error"] == f"recipe {recipe}: RECIPE_FAILED ({ErrorCode(code).name.lower()})", out
    assert out["recipe_load"]["loaded"] is False
    assert out["recipe_load"]["error_code"] == code
    assert block["ACTIVE_RECIPE"] == 1
    assert out["cycles"][0]["code_name"] == "accept"  # recipe 1 still serving


def test_camera_fault_then_reconnection(tmp_path):
    cfg = write_config(tmp_path, {"recipes": _recipes(tmp_path, 1), "startup_recipe": 1}, frames=None)
    (tmp_path / "frames").mkdir()  # an empty replay folder: no camera

    async def main():
        async with running(cfg, inspector_factory=factory()) as d:
            port = port_of(d)
            async with PlcClient("127.0.0.1", port) as plc:
                assert Status.CAMERA_OK not in await plc.status()
                fault = await run_plc_sim("127.0.0.1", port, cycles=1, clear_error=False)
                block = await plc.device_block()
                write_frames(tmp_path / "frames", [50])
                await plc.wait_for(on=Status.CAMERA_OK, timeout_s=3)
                good = await run_plc_sim("127.0.0.1", port, cycles=1)
                return fault, block, good, d.camera.open_attempts

    fault, block, good, attempts = asyncio.run(main())
    assert fault["cycles"][0]["code_name"] == "camera_fault"
    assert block["ERROR_CODE"] == ErrorCode.CAMERA_FAULT and Status(block["STATUS"]) & Status.ERROR
    assert good["cycles"][0]["code_name"] == "accept"
    assert attempts >= 2


def test_replay_without_loop_runs_out_into_a_camera_fault(tmp_path):
    cfg = write_config(
        tmp_path, {"recipes": _recipes(tmp_path, 1), "startup_recipe": 1, "camera": {"loop": False}}, frames=(10, 20)
    )

    async def main():
        async with running(cfg, inspector_factory=factory()) as d:
            return await run_plc_sim("127.0.0.1", port_of(d), cycles=3)

    out = asyncio.run(main())
    assert [c["code_name"] for c in out["cycles"]] == ["accept", "accept", "camera_fault"]


def test_inspection_timeout_and_error_are_rejects_with_error_codes(tmp_path):
    cfg = write_config(tmp_path, {"recipes": _recipes(tmp_path, 1), "startup_recipe": 1, "timeouts": {"inspect_s": 0.1}})

    async def one(make):
        async with running(cfg, inspector_factory=make) as d:
            out = await run_plc_sim("127.0.0.1", port_of(d), cycles=1)
            async with PlcClient("127.0.0.1", port_of(d)) as plc:
                return out["cycles"][0], (await plc.device_block())["ERROR_CODE"]

    slow, slow_error = asyncio.run(one(factory(delay_s=0.4)))
    assert slow["code_name"] == "timeout" and slow_error == ErrorCode.INSPECT_TIMEOUT
    broken, broken_error = asyncio.run(one(factory(error=ValueError("boom"))))
    # an inspector that raises is a bug: INTERNAL_ERROR (7), never "part not found" (1)
    assert broken["accept"] is False and broken_error == ErrorCode.INSPECTION_ERROR
    assert broken["result_code"] == ResultCode.INTERNAL_ERROR == 7 and broken["code_name"] == "internal_error"


def test_trigger_while_busy_sets_missed_trigger_and_clear_error_clears_it(tmp_path):
    cfg = write_config(tmp_path, {"recipes": _recipes(tmp_path, 1), "startup_recipe": 1})

    async def main():
        async with running(cfg, inspector_factory=factory(delay_s=0.3)) as d:
            async with PlcClient("127.0.0.1", port_of(d)) as plc:
                await plc.control(Control.TRIGGER)
                await plc.wait_for(on=Status.BUSY | Status.TRIGGER_ACK, timeout_s=1)
                await plc.control(0)
                await plc.control(Control.TRIGGER)  # second rising edge while busy
                missed = await plc.status()
                await plc.wait_for(on=Status.RESULT_VALID, timeout_s=3)
                await plc.control(Control.CLEAR_ERROR)
                cleared = await plc.status()
                await plc.control(0)
                return missed, cleared, (await plc.device_block())["RESULT_ID"]

    missed, cleared, result_id = asyncio.run(main())
    assert Status.MISSED_TRIGGER in missed and Status.BUSY in missed
    assert Status.MISSED_TRIGGER not in cleared and Status.ERROR not in cleared
    assert result_id == 1  # the missed trigger was not queued


def test_heartbeat_counts_every_period(tmp_path):
    cfg = write_config(tmp_path, {"heartbeat_ms": 50})

    async def main():
        async with running(cfg, inspector_factory=factory()) as d:
            async with PlcClient("127.0.0.1", port_of(d)) as plc:
                a = (await plc.device_block())["HEARTBEAT"]
                await asyncio.sleep(0.5)
                b = (await plc.device_block())["HEARTBEAT"]
        return b - a

    assert 8 <= asyncio.run(main()) <= 11


def test_little_endian_word_order(tmp_path):
    cfg = write_config(tmp_path, {"recipes": _recipes(tmp_path, 1), "startup_recipe": 1, "modbus": {"word_order": "little"}})

    async def main():
        async with running(cfg, inspector_factory=factory()) as d:
            async with PlcClient("127.0.0.1", port_of(d), word_order="little") as plc:
                raw = await plc.read(132, 4)
            return raw, await run_plc_sim("127.0.0.1", port_of(d), cycles=2, word_order="little")

    raw, out = asyncio.run(main())
    assert raw == [0x0000, 0x3F80, 0x0304, 0x0102]
    assert out["ok"], out
    assert [c["tag"] for c in out["cycles"]] == [1, 2], out
    assert out["cycles"][0]["dx_mm"] == pytest.approx(0.1, abs=1e-6), out


def test_teach_reference_survives_a_restart(tmp_path):
    cfg = write_config(tmp_path, {"recipes": _recipes(tmp_path, 1), "startup_recipe": 1}, frames=(40,))
    first, second = factory(), factory()

    async def teach():
        async with running(cfg, inspector_factory=first) as d:
            async with PlcClient("127.0.0.1", port_of(d)) as plc:
                await plc.control(Control.TEACH_REFERENCE)
                await plc.wait_for(on=Status.TEACH_DONE, timeout_s=3)
                await plc.control(0)
                await plc.wait_for(off=Status.TEACH_DONE, timeout_s=1)

    async def after_restart():
        async with running(cfg, inspector_factory=second) as d:
            await run_plc_sim("127.0.0.1", port_of(d), cycles=1)

    asyncio.run(teach())
    doc = json.loads((tmp_path / "state" / "teach" / "recipe-1.json").read_text())
    assert doc["part_id"] == "part1" and np.allclose(np.array(doc["g_T_obj"])[:3, 3], [0.4, -0.5, 0])
    assert first.made[0].references == [None]  # teaching measures against the nominal grasp
    asyncio.run(after_restart())
    [ref] = second.made[0].references
    assert np.allclose(ref, doc["g_T_obj"])


@pytest.mark.parametrize("recipe, frame, code", [(False, 40, ErrorCode.NO_RECIPE), (True, 250, ErrorCode.TEACH_FAILED)])
def test_teach_without_recipe_or_with_a_rejected_part_fails_with_error(tmp_path, recipe, frame, code):
    extra = {"recipes": _recipes(tmp_path, 1), "startup_recipe": 1} if recipe else {}
    cfg = write_config(tmp_path, extra, frames=(frame,))

    async def main():
        async with running(cfg, inspector_factory=factory()) as d:
            async with PlcClient("127.0.0.1", port_of(d)) as plc:
                await plc.control(Control.TEACH_REFERENCE)
                await plc.wait_for(on=Status.READY, off=Status.BUSY, timeout_s=2)
                return await plc.device_block()

    b = asyncio.run(main())
    assert b["ERROR_CODE"] == code and not Status(b["STATUS"]) & Status.TEACH_DONE
    assert not (tmp_path / "state" / "teach" / "recipe-1.json").exists()


def test_rejected_frames_are_kept_with_a_cap_and_status_finds_the_last(tmp_path, capsys):
    cfg = write_config(
        tmp_path,
        {"recipes": _recipes(tmp_path, 1), "startup_recipe": 1, "state": {"keep_rejected": True, "rejected_max_files": 3}},
        frames=(250,),
    )

    async def main():
        async with running(cfg, inspector_factory=factory()) as d:
            await run_plc_sim("127.0.0.1", port_of(d), cycles=5)
            await wait_until(lambda: (tmp_path / "state" / "last_result.json").exists() and
                             json.loads((tmp_path / "state" / "last_result.json").read_text())["result_id"] == 5)

    asyncio.run(main())
    files = sorted((tmp_path / "state" / "rejected").glob("*.png"))
    assert len(files) == 3 and files[-1].name.endswith("-r00005-pin_defect.png")
    from service.cli import main as cli

    assert cli(["status", "--config", cfg["source"], "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["last_rejected_image"] == str(files[-1])
    assert s["last_result"]["result_id"] == 5 and s["last_result"]["rejected_image"] == str(files[-1])
    assert s["daemon"]["running"] is False and s["daemon"]["active_recipe"] == 1


class _BadInspector:
    def __init__(self, bundle, result):
        self.result = result

    def inspect(self, image, *, reference_g_T_obj=None):
        return self.result


@pytest.mark.parametrize(
    "bad",
    [
        InspectionResult(ResultCode.ACCEPT, correction_dx_mm=float("nan")),
        InspectionResult(ResultCode.ACCEPT, pins=("pin 0 ok",)),
        InspectionResult(ResultCode.ACCEPT, g_T_obj=(1.0,) * 15),
        "accept",
    ],
)
def test_an_implausible_inspector_answer_never_reaches_the_plc_as_accept(tmp_path, bad):
    cfg = write_config(tmp_path, {"recipes": _recipes(tmp_path, 1), "startup_recipe": 1})

    async def main():
        async with running(cfg, inspector_factory=lambda b: _BadInspector(b, bad)) as d:
            out = await run_plc_sim("127.0.0.1", port_of(d), cycles=2)
            async with PlcClient("127.0.0.1", port_of(d)) as plc:
                return out, await plc.device_block()

    out, block = asyncio.run(main())
    assert out["ok"] and not any(c["accept"] for c in out["cycles"])
    assert out["cycles"][0]["code_name"] == "internal_error" and block["ERROR_CODE"] == ErrorCode.INSPECTION_ERROR


def test_an_unexpected_failure_inside_a_cycle_still_answers_the_plc(tmp_path, monkeypatch):
    cfg = write_config(tmp_path, {"recipes": _recipes(tmp_path, 1), "startup_recipe": 1})

    async def broken(self, recipe, trigger_ns, reference):
        raise RuntimeError("a bug")

    monkeypatch.setattr(Cycle, "grab_and_inspect", broken)

    async def main():
        async with running(cfg, inspector_factory=factory()) as d:
            return await run_plc_sim("127.0.0.1", port_of(d), cycles=2)

    out = asyncio.run(main())
    assert out["ok"] and [c["code_name"] for c in out["cycles"]] == ["internal_error"] * 2
    assert out["cycles"][1]["error_code"] == ErrorCode.INSPECTION_ERROR
