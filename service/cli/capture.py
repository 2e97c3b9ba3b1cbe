"""``pinspect capture --frames N DIR``: the running daemon saves the next N triggers' frames (``service.daemon.capture``).

Like ``pinspect status`` this goes through the daemon's state folder: the request is a file there
that the daemon takes within a quarter second, and its answer is the folder's capture.json.
"""

from __future__ import annotations

import argparse
import json
import secrets
import time
from pathlib import Path

from service.cli.common import add_config_flag
from service.core.atomic_file import atomic_write
from service.core.cli_support import Report, add_json_flag
from service.core.errors import UserError
from service.daemon.capture import MAX_FRAMES, REQUEST_FILE
from service.daemon.config import load_config
from service.daemon.state import StateDir


def capture_line(c: dict) -> str:
    """A capture's state (capture.json) in words, for ``pinspect capture`` and ``pinspect status``."""
    if c.get("frames_wanted") is None:  # refused before it started
        return f"capture {c['state']}: {c.get('error')}"
    where = f"{c['frames_saved']} of {c['frames_wanted']} frames in {c['dir']}"
    skipped = f", {c['skipped']} triggers skipped" if c.get("skipped") else ""
    error = f": {c['error']}" if c.get("error") else ""
    return f"capture {c['state']}: {where}{skipped}{error}"


def _capture(args) -> Report:
    state = StateDir(load_config(args.config)["state"]["dir"])
    daemon = state.summary()["daemon"]
    if not daemon or not daemon.get("running"):
        raise UserError(f"the daemon is not running (state folder {state.path}): a capture saves the frames it grabs")
    folder = Path(args.dir).resolve()  # the daemon's working folder is not this one
    request_id = secrets.token_hex(8)
    request = state.path / REQUEST_FILE
    atomic_write(request, json.dumps({"id": request_id, "frames": args.frames, "dir": str(folder)}).encode(), durable=False)
    deadline = time.monotonic() + args.timeout
    while (doc := state.summary()["capture"] or {}).get("request_id") != request_id:
        if time.monotonic() > deadline:
            request.unlink(missing_ok=True)
            raise UserError(f"the daemon did not take the capture request within {args.timeout:g} s (pinspect status)")
        time.sleep(0.05)
    if doc["state"] == "failed":
        raise UserError(doc["error"])
    b = doc["bundle"]
    text = (f"capturing the next {args.frames} triggers' frames ({b['part']} v{b['version']}, {b['views']} view(s)) into "
            f"{folder}; pinspect status shows how many are saved")
    return Report(doc, text)


def _frames(text: str) -> int:
    value = int(text)
    if not 1 <= value <= MAX_FRAMES:
        raise argparse.ArgumentTypeError(f"must be 1..{MAX_FRAMES}, got {value}")
    return value


def add_commands(sub) -> None:
    """Register this group's commands on the ``pinspect`` sub-parser."""
    p = sub.add_parser("capture", help="the running daemon saves the next N triggers' frames as grabbed (commissioning)")
    p.add_argument("--frames", type=_frames, required=True, metavar="N", help=f"triggers to save, 1..{MAX_FRAMES}")
    p.add_argument("dir", help="folder on this device for the frames (created; must hold no frames yet)")
    add_config_flag(p)
    p.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for the daemon to take the request")
    add_json_flag(p)
    p.set_defaults(func=_capture)
