"""``pinspect plc-sim``: the PLC's side of the whole handshake, for commissioning, the demo and the tests.

Drives the DESIGN.md handshake over Modbus TCP exactly as a PLC program would:
first CLEAR_ERROR (each run starts from a clean ERROR state), then an
optional recipe load, then per cycle CYCLE_TAG -> TRIGGER -> wait RESULT_VALID
-> read the result block -> drop TRIGGER -> RESULT_ACK.  Times each cycle from
sending the trigger to seeing RESULT_VALID (host clock, ms; resolution one
status poll, 2 ms by default like a fast PLC task).
"""

from __future__ import annotations

import asyncio
import statistics
import time

from service.modbus.client import POLL_S, LinkError, PlcClient
from service.modbus.registers import Control, ErrorCode, Status
from service.vision.result import ResultCode


def _percentile(values: list[float], q: float) -> float:
    s = sorted(values)
    return s[min(len(s) - 1, max(0, round(q * (len(s) - 1))))]


def _code_name(code: int, enum) -> str:
    try:
        return enum(code).name.lower()
    except ValueError:
        return f"unknown_{code}"


async def _load_recipe(plc: PlcClient, recipe: int, timeout_s: float) -> dict:
    await plc.wait_for(on=Status.READY, timeout_s=timeout_s)
    await plc.control(0, recipe=recipe)
    await plc.control(Control.RECIPE_LOAD)
    deadline = time.monotonic() + timeout_s
    while not (s := await plc.status()) & (Status.RECIPE_DONE | Status.RECIPE_FAILED):
        if time.monotonic() > deadline:
            raise LinkError(f"recipe {recipe}: no RECIPE_DONE / RECIPE_FAILED within {timeout_s} s")
        await asyncio.sleep(plc.poll_s)
    block = await plc.device_block()
    await plc.control(0)
    await plc.wait_for(off=Status.RECIPE_DONE | Status.RECIPE_FAILED, timeout_s=timeout_s)
    return {
        "recipe": recipe,
        "loaded": bool(s & Status.RECIPE_DONE),
        "active_recipe": block["ACTIVE_RECIPE"],
        "error_code": block["ERROR_CODE"],
        "error_name": _code_name(block["ERROR_CODE"], ErrorCode),
    }


async def _cycle(plc: PlcClient, tag: int, timeout_s: float) -> dict:
    await plc.wait_for(on=Status.READY, off=Status.BUSY, timeout_s=timeout_s)
    await plc.control(0, tag=tag)
    t0 = time.perf_counter()
    await plc.control(Control.TRIGGER)
    await plc.wait_for(on=Status.RESULT_VALID, timeout_s=timeout_s)
    t1 = time.perf_counter()
    b = await plc.device_block()
    status = Status(b["STATUS"])
    await plc.control(0)
    await plc.wait_for(off=Status.TRIGGER_ACK, timeout_s=timeout_s)
    await plc.control(Control.RESULT_ACK)
    await plc.wait_for(off=Status.RESULT_VALID, timeout_s=timeout_s)
    await plc.control(0)
    if b["CYCLE_TAG_ECHO"] != tag:
        raise LinkError(f"cycle tag echo {b['CYCLE_TAG_ECHO']} != {tag} (word order or map mismatch?)")
    return {
        "tag": tag,
        "result_id": b["RESULT_ID"],
        "result_code": b["RESULT_CODE"],
        "code_name": _code_name(b["RESULT_CODE"], ResultCode),
        "accept": bool(status & Status.ACCEPT),
        "dx_mm": b["DX_MM"],
        "dy_mm": b["DY_MM"],
        "dtheta_deg": b["DTHETA_DEG"],
        "match_score": b["MATCH_SCORE"],
        "worst_pin_score": b["WORST_PIN"],
        "failed_pin_count": b["FAILED_PIN_COUNT"],
        "pins_ok": b["PINS_OK"],
        "error_code": b["ERROR_CODE"],
        "device_cycle_ms": b["CYCLE_MS"],
        "trigger_to_valid_ms": 1000 * (t1 - t0),
        "result_valid_at_s": t1,  # time.perf_counter() (CLOCK_MONOTONIC on Linux): comparable across processes of a host
    }


async def run_plc_sim(
    host: str,
    port: int,
    *,
    cycles: int,
    recipe: int | None = None,
    unit_id: int = 1,
    word_order: str = "big",
    timeout_s: float = 5.0,
    clear_error: bool = True,
    poll_s: float = POLL_S,
) -> dict:
    """Run the handshake ``cycles`` times; returns a JSON-ready dict (``ok`` False when a step or the recipe load failed)."""
    out: dict = {"host": host, "port": port, "recipe_load": None, "cycles": []}
    async with PlcClient(host, port, unit_id=unit_id, word_order=word_order, timeout_s=timeout_s, poll_s=poll_s) as plc:
        try:
            await plc.wait_for(on=Status.ONLINE, timeout_s=timeout_s)
            if clear_error:
                await plc.control(Control.CLEAR_ERROR)
                await plc.control(0)
            if recipe is not None:
                out["recipe_load"] = await _load_recipe(plc, recipe, timeout_s)
            for i in range(cycles):  # after a failed load the device serves its previous recipe, as a PLC sees it
                out["cycles"].append(await _cycle(plc, i + 1, timeout_s))
            load = out["recipe_load"]
            out["ok"] = load is None or load["loaded"]
            if not out["ok"]:
                out["error"] = f"recipe {recipe}: RECIPE_FAILED ({load['error_name']})"
        except LinkError as e:
            out["ok"], out["error"] = False, str(e)
    times = [c["trigger_to_valid_ms"] for c in out["cycles"]]
    codes: dict[str, int] = {}
    for c in out["cycles"]:
        codes[c["code_name"]] = codes.get(c["code_name"], 0) + 1
    out["summary"] = {
        "cycles": len(times),
        "accepted": sum(c["accept"] for c in out["cycles"]),
        "codes": codes,
        "trigger_to_valid_ms": {
            "median": statistics.median(times),
            "p99": _percentile(times, 0.99),
            "max": max(times),
        }
        if times
        else None,
    }
    return out


async def teach_reference(host: str, port: int, *, recipe: int | None = None, unit_id: int = 1, word_order: str = "big",
                          timeout_s: float = 10.0, poll_s: float = POLL_S) -> dict:
    """TEACH_REFERENCE over Modbus, as the PLC sends it (after CLEAR_ERROR, and a recipe load first when
    ``recipe`` is not the active one): ``ok`` with the taught cycle's values, or the ERROR_CODE why not."""
    async with PlcClient(host, port, unit_id=unit_id, word_order=word_order, timeout_s=timeout_s, poll_s=poll_s) as plc:
        await plc.wait_for(on=Status.ONLINE, timeout_s=timeout_s)
        await plc.control(Control.CLEAR_ERROR)
        await plc.control(0)
        load = None
        if recipe is not None and (await plc.device_block())["ACTIVE_RECIPE"] != recipe:
            load = await _load_recipe(plc, recipe, timeout_s)
            if not load["loaded"]:
                return {"ok": False, "recipe_load": load, "error_code": load["error_code"], "error_name": load["error_name"]}
        await plc.wait_for(on=Status.READY, timeout_s=timeout_s)
        await plc.control(Control.TEACH_REFERENCE)
        deadline = time.monotonic() + timeout_s
        while (s := await plc.status()) & Status.BUSY or not s & (Status.TEACH_DONE | Status.ERROR):
            if time.monotonic() > deadline:
                raise LinkError(f"teach: no TEACH_DONE / ERROR within {timeout_s} s")
            await asyncio.sleep(plc.poll_s)
        b = await plc.device_block()
        await plc.control(0)
        ok = bool(s & Status.TEACH_DONE)
        return {"ok": ok, "recipe_load": load, "active_recipe": b["ACTIVE_RECIPE"], "error_code": 0 if ok else b["ERROR_CODE"],
                "error_name": "none" if ok else _code_name(b["ERROR_CODE"], ErrorCode)}

