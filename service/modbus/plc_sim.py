"""``pinspect plc-sim``: the PLC's side of the whole handshake, for commissioning, the demo and the tests.

Drives the DESIGN.md handshake over Modbus TCP exactly as a PLC program would:
first CLEAR_ERROR (each run starts from a clean ERROR state), then an
optional recipe load, then per cycle CYCLE_TAG -> TRIGGER -> wait RESULT_VALID
-> read the result block -> drop TRIGGER -> RESULT_ACK.  Times each cycle from
sending the trigger to seeing RESULT_VALID (host clock, ms; resolution one
status poll, 2 ms by default like a fast PLC task).

A recipe of several views (VIEWS_EXPECTED > 1) is driven per part: for each view VIEW ->
TRIGGER -> wait VIEW_DONE (the robot may move on) or RESULT_VALID (the final view, or the
part rejected early) -> drop TRIGGER -> RESULT_ACK; ``view_order`` sends other VIEW values
(commissioning a PLC program's error path: a view out of order is answered VIEW_MISSING).
"""

from __future__ import annotations

import asyncio
import statistics
import time

from service.modbus import registers as R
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
    # result_valid_at_s: time.perf_counter() (CLOCK_MONOTONIC on Linux), comparable across processes of a host
    return {**_result(b, status, tag), "trigger_to_valid_ms": 1000 * (t1 - t0), "result_valid_at_s": t1}


async def _wait_any(plc: PlcClient, bits: Status, timeout_s: float) -> Status:
    """Poll STATUS until any of ``bits`` is set."""
    deadline = time.monotonic() + timeout_s
    while not (s := await plc.status()) & bits:
        if time.monotonic() > deadline:
            raise LinkError(f"timeout after {timeout_s} s waiting for any of {bits!r}; STATUS={s!r}")
        await asyncio.sleep(plc.poll_s)
    return s


async def _part(plc: PlcClient, tag: int, order: list[int], timeout_s: float) -> dict:
    """One part over several views (see the module docstring): the final result with each view's step."""
    steps, b, status = [], None, Status(0)
    t_part = time.perf_counter()
    for view in order:
        await plc.wait_for(on=Status.READY, off=Status.BUSY, timeout_s=timeout_s)
        await plc.write(R.BY_NAME["VIEW"].address, [view])
        await plc.control(0, tag=tag)
        t0 = time.perf_counter()
        await plc.control(Control.TRIGGER)
        status = await _wait_any(plc, Status.VIEW_DONE | Status.RESULT_VALID, timeout_s)
        t1 = time.perf_counter()
        final = bool(status & Status.RESULT_VALID)
        echo = (await plc.read(R.BY_NAME["VIEW_ECHO"].address, 1))[0]
        if final:
            b = await plc.device_block()
        steps.append({"view": view, "view_done": not final, "view_echo": echo, "trigger_to_step_ms": 1000 * (t1 - t0),
                      "step_at_s": t1})
        await plc.control(0)
        await plc.wait_for(off=Status.TRIGGER_ACK, timeout_s=timeout_s)
        await plc.control(Control.RESULT_ACK)
        await plc.wait_for(off=Status.RESULT_VALID | Status.VIEW_DONE, timeout_s=timeout_s)
        await plc.control(0)
        if final:
            break
    if b is None:
        raise LinkError(f"part #{tag}: views {order} sent, no RESULT_VALID after the last (VIEWS_EXPECTED larger?)")
    out = _result(b, status, tag)
    out.update(views=steps, tilt_deg=b["TILT_DEG"], view_echo=b["VIEW_ECHO"],
               trigger_to_valid_ms=steps[-1]["trigger_to_step_ms"], result_valid_at_s=steps[-1]["step_at_s"],
               part_ms=1000 * (time.perf_counter() - t_part))
    return out


def _result(b: dict, status: Status, tag: int) -> dict:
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
        "pins_checked": b["PINS_CHECKED"],
        "error_code": b["ERROR_CODE"],
        "device_cycle_ms": b["CYCLE_MS"],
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
    view_order: list[int] | None = None,
) -> dict:
    """Run the handshake ``cycles`` times (parts, with several views); returns a JSON-ready dict (``ok`` False
    when a step or the recipe load failed).  ``view_order``: the VIEW values sent per part (default 0, 1, ...
    up to the device's VIEWS_EXPECTED)."""
    out: dict = {"host": host, "port": port, "recipe_load": None, "cycles": []}
    async with PlcClient(host, port, unit_id=unit_id, word_order=word_order, timeout_s=timeout_s, poll_s=poll_s) as plc:
        try:
            await plc.wait_for(on=Status.ONLINE, timeout_s=timeout_s)
            if clear_error:
                await plc.control(Control.CLEAR_ERROR)
                await plc.control(0)
            if recipe is not None:
                out["recipe_load"] = await _load_recipe(plc, recipe, timeout_s)
            views = (await plc.device_block())["VIEWS_EXPECTED"]
            out["views_expected"] = views
            order = list(view_order) if view_order is not None else list(range(max(views, 1)))
            for i in range(cycles):  # after a failed load the device serves its previous recipe, as a PLC sees it
                if views > 1 or view_order is not None:
                    out["cycles"].append(await _part(plc, i + 1, order, timeout_s))
                else:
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

