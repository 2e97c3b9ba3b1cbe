"""Teaching the reference in-hand pose: from the part in the gripper (TEACH_REFERENCE) or offline from a frame.

Only an accepted part teaches: a bent pin or a pose out of range must not become the reference.
Nor a pose farther from the bundle's nominal grasp than ``teach:`` allows: every later correction
moves by the taught offset, so a stray or hostile teach would insert every part off. Nor one farther
than that from the current reference: each teach moves every correction by at most the limit, and
every teach is logged with who asked, the old and the new pose.
"""

from __future__ import annotations

import functools
import logging
import math
from typing import Awaitable, Callable

import numpy as np

from service.bundle.archive import Bundle
from service.core import transforms as T
from service.core.errors import UserError
from service.daemon.recipes import ActiveRecipe, with_min_score
from service.daemon.state import StateDir
from service.daemon.worker import Worker
from service.modbus.handshake import RegisterImage
from service.modbus.registers import ErrorCode
from service.vision.result import InspectionResult

log = logging.getLogger("pinspect")


def teach_refusal(bundle: Bundle, result: InspectionResult, limits: dict,
                  reference: np.ndarray | None = None) -> tuple[ErrorCode, str] | None:
    """Why ``result`` must not become the reference (ERROR_CODE, reason), or None: only an accepted part
    teaches, and only at most ``limits`` (the config's ``teach:``) from the bundle's nominal grasp and from
    the current ``reference`` (4x4 mm, None = none taught), so no series of teaches drifts further."""
    if not result.accept or result.g_T_obj is None:
        return ErrorCode.TEACH_FAILED, result.message or result.code.name.lower()
    g_T_obj = np.asarray(result.g_T_obj, dtype=np.float64).reshape(4, 4)
    origins = [("the nominal grasp", np.asarray(bundle.manifest["grasp"]["g_T_obj"], dtype=np.float64))]
    if reference is not None:
        origins.append(("the current reference", np.asarray(reference, dtype=np.float64).reshape(4, 4)))
    for name, origin in origins:
        shift_mm, turn_deg = pose_offset(g_T_obj, origin)
        if shift_mm > limits["max_offset_mm"] or abs(turn_deg) > limits["max_offset_deg"]:
            return ErrorCode.TEACH_OUT_OF_RANGE, (
                f"the part lies {shift_mm:.3f} mm and {turn_deg:.2f} deg from {name} (teach.max_offset_mm "
                f"{limits['max_offset_mm']:g}, teach.max_offset_deg {limits['max_offset_deg']:g})")
    return None


def offset_from_nominal(bundle: Bundle, g_T_obj: np.ndarray) -> tuple[float, float]:
    """(shift in the finger plane mm, turn about the closing axis deg) of ``g_T_obj`` from the bundle's grasp."""
    return pose_offset(g_T_obj, np.asarray(bundle.manifest["grasp"]["g_T_obj"], dtype=np.float64))


def pose_offset(g_T_obj: np.ndarray, g_T_origin: np.ndarray) -> tuple[float, float]:
    """(shift in the finger plane mm, turn about the closing axis deg) of ``g_T_obj`` from ``g_T_origin``."""
    d = g_T_obj @ T.invert(g_T_origin)
    return math.hypot(d[0, 3], d[1, 3]), math.degrees(math.atan2(d[1, 0], d[0, 0]))


def _describe(g_T_obj: np.ndarray | None) -> str:
    """A taught pose for the log: x, y (mm) and the turn about the closing axis (deg)."""
    if g_T_obj is None:
        return "nominal grasp"
    return f"x {g_T_obj[0, 3]:.3f} mm, y {g_T_obj[1, 3]:.3f} mm, {math.degrees(math.atan2(g_T_obj[1, 0], g_T_obj[0, 0])):.2f} deg"


async def teach_from_gripper(recipe: ActiveRecipe | None, grab_and_inspect: Callable[[], Awaitable], *,
                             image: RegisterImage, state: StateDir, io: Worker, limits: dict, source: str) -> bool:
    """TEACH_REFERENCE: grab, inspect against the nominal grasp (``grab_and_inspect()`` gives the cycle's
    ``Outcome``), store the measured pose for ``recipe``; True when a reference was stored (TEACH_DONE).
    ``source`` (who asked) is logged with the old and the new pose."""
    if recipe is not None and recipe.views > 1:
        log.warning("teach: recipe %d inspects %d views; a reference is taught from one-view recipes only",
                    recipe.number, recipe.views)
        image.teach_failed(ErrorCode.TEACH_FAILED)
        return False
    out = await grab_and_inspect()
    r = recipe
    if out.error is not None or r is None:
        code, why = out.error or ErrorCode.TEACH_FAILED, out.result.message or out.result.code.name.lower()
    else:
        code, why = teach_refusal(r.bundle, out.result, limits, r.reference_g_T_obj) or (None, "")
    if code is not None:
        log.warning("teach: no reference taught for %s (%s)%s", source, why,
                    f"; recipe {r.number} keeps its reference" if r else "")
        image.teach_failed(code)
        return False
    m = np.asarray(out.result.g_T_obj, dtype=np.float64).reshape(4, 4)
    save = functools.partial(state.save_teach_reference, r.number, m, part_id=r.bundle.part_id, part_version=r.bundle.version)
    try:
        path = await io.run(save)
    except OSError as e:
        log.error("teach: could not store the reference: %s", e)
        image.teach_failed(ErrorCode.STATE_WRITE_FAILED)
        return False
    old, r.reference_g_T_obj = r.reference_g_T_obj, m
    log.info("teach: recipe %d reference taught by %s: %s -> %s (stored in %s)",
                r.number, source, _describe(old), _describe(m), path)
    image.teach_done()
    return True


def teach_from_frame(cfg: dict, number: int, frame_file: str) -> dict:
    """Teach recipe ``number`` offline from an image file into the config's state folder, without the daemon
    (a running one takes it at its next recipe load): ``{"ok", "result", "path" | "error_code", "reason"}``."""
    from service.bundle.store import store_for
    from service.cameras.images import read_frame_file
    from service.vision.pipeline import Inspector

    recipe = next((r for r in cfg["recipes"] if r["number"] == number), None)
    if recipe is None:
        raise UserError(f"--recipe {number or '(none)'}: not in {cfg['source']} (recipes: "
                        f"{', '.join(str(r['number']) for r in cfg['recipes']) or 'none'})")
    store = store_for(cfg)
    bundle = store.read(recipe["bundle"] or store.active_path(recipe["part"]))
    picture = read_frame_file(frame_file, "--frame")
    result = Inspector(with_min_score(bundle, recipe["min_score"])).inspect(picture)
    state = StateDir(cfg["state"]["dir"])
    refused = teach_refusal(bundle, result, cfg["teach"], state.teach_reference(number, part_id=bundle.part_id))
    data = {"mode": "offline", "recipe": number, "frame": frame_file, "result": result.to_dict()}
    if refused is not None:
        return {**data, "ok": False, "error_code": int(refused[0]), "error_name": refused[0].name.lower(), "reason": refused[1]}
    state.prepare()
    path = state.save_teach_reference(number, result.g_T_obj, part_id=bundle.part_id, part_version=bundle.version)
    return {**data, "ok": True, "path": str(path)}
