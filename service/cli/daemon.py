"""``pinspect run | status | plc-sim``: the daemon, what its state folder says, and the PLC side of its handshake."""

from __future__ import annotations

import argparse
import asyncio
import importlib.util
import logging

from service.cli.common import add_config_flag, quiet_pymodbus
from service.core.cli_support import Report, add_json_flag, extra_needed
from service.core.errors import UserError
from service.daemon.config import check_files, load_config


def _run(args) -> Report:
    from service.daemon import app
    from service.daemon.log import configure_logging

    cfg = load_config(args.config)
    if cfg["camera"]["source"] == "depthai" and importlib.util.find_spec("depthai") is None:
        # refuse at start: the camera runner would retry a camera that can never open
        raise extra_needed("oak", f"{args.config}: camera.source depthai")
    if args.validate_config:
        check_files(cfg)  # the daemon starts without them (a state the PLC sees); a check says they are missing
        return Report({"config": str(args.config), "valid": True}, f"{args.config}: valid")
    handler = configure_logging()
    try:
        asyncio.run(app.serve(cfg))
    finally:
        logging.getLogger().removeHandler(handler)
    return Report({"config": str(args.config), "stopped": True})


def _view_order(text: str | None) -> list[int] | None:
    if text is None:
        return None
    try:
        order = [int(v) for v in text.split(",")]
    except ValueError:
        raise UserError(f"--view-order {text!r}: expected view numbers separated by commas, e.g. 0,1") from None
    if not order or min(order) < 0 or max(order) > 0xFFFF:
        raise UserError(f"--view-order {text!r}: view numbers must be 0..65535")
    return order


def _plc_sim(args) -> Report:
    from service.modbus.plc_sim import run_plc_sim

    quiet_pymodbus()
    if args.poll_ms < 0:
        raise UserError(f"--poll-ms {args.poll_ms}: must be >= 0")
    out = asyncio.run(
        run_plc_sim(
            args.host,
            args.port,
            cycles=args.cycles,
            recipe=args.recipe,
            unit_id=args.unit_id,
            word_order=args.word_order,
            timeout_s=args.timeout,
            poll_s=args.poll_ms / 1000,
            view_order=_view_order(args.view_order),
        )
    )
    lines = []
    if out["recipe_load"]:
        r = out["recipe_load"]
        lines.append(f"recipe {r['recipe']}: {'loaded' if r['loaded'] else 'FAILED (' + r['error_name'] + ')'}")
    for c in out["cycles"]:
        views = "".join(f"  view {v['view']} {'VIEW_DONE' if v['view_done'] else 'result'} {v['trigger_to_step_ms']:.1f} ms"
                        for v in c.get("views", ()))
        tilt = f"  tilt {c['tilt_deg']:.2f}°" if "tilt_deg" in c else ""
        lines.append(
            f"#{c['tag']}: {c['code_name']:<17} dx {c['dx_mm']:+.3f} mm  dy {c['dy_mm']:+.3f} mm  "
            f"dθ {c['dtheta_deg']:+.3f}°{tilt}  score {c['match_score']:.3f}  failed pins {c['failed_pin_count']}  "
            f"{c['trigger_to_valid_ms']:.1f} ms{views}"
        )
    t = out["summary"]["trigger_to_valid_ms"]
    if t:
        lines.append(f"{len(out['cycles'])} cycles, trigger -> RESULT_VALID median {t['median']:.2f} ms, p99 {t['p99']:.2f} ms")
    if not out["ok"]:
        lines.append(f"error: {out['error']}")
    return Report(out, "\n".join(lines), ok=out["ok"])


def _status(args) -> Report:
    from service.cli.capture import capture_line
    from service.daemon.state import StateDir
    from service.daemon.status import kernels_line

    if args.state_dir:
        state_dir = args.state_dir
    else:
        state_dir = load_config(args.config)["state"]["dir"]
    s = StateDir(state_dir).summary()
    d = s["daemon"]
    if d is None:
        lines = [f"{state_dir}: the daemon has not run here"]
    else:
        modbus = f"modbus {d['modbus'][0]}:{d['modbus'][1]}" if d.get("modbus") else "modbus not open"
        recipe = f"recipe {d['active_recipe']} ({d['part']['id']} v{d['part']['version']})" if d.get("part") else "no recipe"
        if d.get("running"):
            camera = "camera ok" if d.get("camera_ok") else f"camera fault: {d.get('camera_fault')}"
            kernels = f", {kernels_line(d['kernels'])}" if d.get("kernels") else ""  # a state folder of an older version has none
            lines = [f"pinspect: running (pid {d['pid']}), {modbus}, {recipe}, {camera}{kernels}"]
        else:  # what a stopped daemon last served; its camera state is not known now
            at = f" {d['updated_at']}" if d.get("updated_at") else ""
            lines = [f"pinspect: not running (its last status{at}: {modbus}, {recipe})"]
    r = s["last_result"]
    if r:
        lines.append(
            f"last result #{r['result_id']} ({r['at']}): {r['code_name']}, dx {r['correction_dx_mm']:+.3f} mm, "
            f"dy {r['correction_dy_mm']:+.3f} mm, dθ {r['correction_dtheta_deg']:+.3f}°, failed pins {r['failed_pins']}"
        )
    for number, t in s["teach_references"].items():
        lines.append(f"recipe {number}: reference taught {t['taught_at']} ({t['part_id']} v{t['part_version']})")
    if s["capture"]:
        lines.append(capture_line(s["capture"]))
    lines.append(f"last rejected image: {s['last_rejected_image'] or 'none'}")
    return Report(s, "\n".join(lines))


def _port(text: str) -> int:
    value = int(text)
    if not 1 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"port must be 1..65535, got {value}")
    return value


def add_commands(sub) -> None:
    """Register this group's commands on the ``pinspect`` sub-parser."""
    p = sub.add_parser("run", help="the device daemon: camera, bundles, Modbus, systemd notify")
    add_config_flag(p)
    p.add_argument("--validate-config", action="store_true", help="check the config and exit")
    add_json_flag(p)
    p.set_defaults(func=_run)

    p = sub.add_parser("plc-sim", help="play the PLC: recipe load and N trigger handshakes over Modbus TCP")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=_port, default=502)
    p.add_argument("--cycles", type=int, default=1, help="trigger handshakes to run (default 1)")
    p.add_argument("--recipe", type=int, help="load this recipe number first")
    p.add_argument("--unit-id", type=int, default=1, help="Modbus unit id (default 1)")
    p.add_argument("--word-order", choices=("big", "little"), default="big", help="32-bit word order of the device")
    p.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for each handshake step")
    p.add_argument("--poll-ms", type=float, default=2.0, help="ms between STATUS polls, like a PLC task's scan (default 2)")
    p.add_argument("--view-order", help="VIEW values sent per part, e.g. '0,1' (default: 0 .. VIEWS_EXPECTED - 1; "
                                        "another order commissions the PLC's VIEW_MISSING path)")
    add_json_flag(p)
    p.set_defaults(func=_plc_sim)

    p = sub.add_parser("status", help="what the daemon's state folder says: recipe, last result, last rejected image")
    where = p.add_mutually_exclusive_group()
    add_config_flag(where)
    where.add_argument("--state-dir", help="read this state folder instead of the config's")
    add_json_flag(p)
    p.set_defaults(func=_status)
