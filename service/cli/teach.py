"""``pinspect teach``: TEACH_REFERENCE on the running daemon, or offline from a frame file (``service.daemon.teach``)."""

from __future__ import annotations

import asyncio

from service.cli.common import add_config_flag, quiet_pymodbus
from service.core.cli_support import Report, add_json_flag
from service.daemon.config import load_config


def _teach(args) -> Report:
    """On the running daemon over its Modbus port (the part in the gripper now), or offline on a frame file
    into the state folder (taken at the daemon's next recipe load)."""
    cfg = load_config(args.config)
    number = args.recipe or cfg["startup_recipe"] or (cfg["recipes"][0]["number"] if len(cfg["recipes"]) == 1 else 0)
    if args.frame:
        from service.daemon.teach import teach_from_frame

        out = teach_from_frame(cfg, number, args.frame)
        text = (f"recipe {number}: reference taught from {args.frame} into {out['path']} "
                "(a running daemon takes it at its next recipe load or restart)" if out["ok"]
                else f"teach refused ({out['reason']}); the old reference stays")
        return Report(out, text, ok=out["ok"])
    from service.modbus.plc_sim import teach_reference

    quiet_pymodbus()
    m = cfg["modbus"]
    host = "127.0.0.1" if m["host"] in ("0.0.0.0", "::") else m["host"]
    out = asyncio.run(teach_reference(host, m["port"], recipe=args.recipe, unit_id=m["unit_id"], word_order=m["word_order"],
                                      timeout_s=args.timeout))
    out.update(mode="daemon", host=host, port=m["port"])
    text = (f"recipe {out['active_recipe']}: reference taught by the running daemon (pinspect status shows it)" if out["ok"]
            else f"teach failed: ERROR_CODE {out['error_code']} {out['error_name']} (the old reference stays)")
    return Report(out, text, ok=out["ok"])


def add_commands(sub) -> None:
    """Register this group's commands on the ``pinspect`` sub-parser."""
    p = sub.add_parser("teach", help="TEACH_REFERENCE: on the running daemon (the part in the gripper now) or --frame offline")
    add_config_flag(p)
    p.add_argument("--recipe", type=int, help="recipe to teach (loaded first if another is active); default the active one")
    p.add_argument("--frame", help="teach offline from this image file into the state folder, without the daemon")
    p.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for the daemon's answer")
    add_json_flag(p)
    p.set_defaults(func=_teach)
