"""The device configuration (``/etc/pinspect/pinspect.yaml``): schema, loading and path resolution.

Validated on load with ``service.core.config_schema`` (unknown keys refused, errors
``FILE:LINE: key: problem``); relative paths are taken from the config file's
folder.  The configuration never changes while the daemon runs.
Example with every key: ``deploy/pinspect.example.yaml``.
"""

from __future__ import annotations

import ipaddress
from pathlib import Path

from service.bundle.store import check_part_id
from service.core import config_schema as cs
from service.core.config_schema import ConfigError, ListOf, Section, Value, non_negative, positive
from service.core.errors import UserError
from service.modbus.registers import WORD_ORDERS

DEFAULT_PATH = Path("/etc/pinspect/pinspect.yaml")
CAMERA_SOURCES = ("replay", "folder", "depthai")
MIN_TOKEN_CHARS = 16


def _within(lo: int, hi: int, what: str):
    """A check that an integer lies in lo..hi; ``what`` names it in the error ("must be WHAT, got V")."""
    def check(v) -> str | None:
        return None if lo <= v <= hi else f"must be {what}, got {v}"
    return check


def _parses(parse, what: str):
    """A check that ``parse`` accepts the text (raises ValueError otherwise)."""
    def check(v) -> str | None:
        try:
            parse(v)
        except ValueError:
            return f"must be {what}, got {v!r}"
        return None
    return check


_port = _within(1, 65535, "a TCP port 1..65535")  # 0 would be a random port no PLC can find
# 0 is the broadcast address; 255 is the spec's "unit id not used" for TCP end devices
_unit = _within(1, 255, "a Modbus unit id 1..255")
_rtu_unit = _within(1, 247, "a Modbus RTU address 1..247")
_connections = _within(1, 1024, "1..1024 connections")
_web_idle = _within(1, 3600, "1..3600 s")
_recipe_number = _within(1, 65535, "a recipe number 1..65535")
_history = _within(1, 500, "1..500 results")
_byte = _within(0, 255, "0..255")
_network = _parses(lambda v: ipaddress.ip_network(v, strict=False),
                   "an IP address or network such as 10.0.0.5 or 10.0.1.0/24")
_address = _parses(ipaddress.ip_address, "an IP address such as 127.0.0.1 or 0.0.0.0")


def _public_key(v) -> str | None:
    try:
        ok = len(bytes.fromhex(v)) == 32
    except ValueError:
        ok = False
    return None if ok else "must be an ed25519 public key as 64 hex digits"


def _part_id(v) -> str | None:
    if not v:  # a recipe with a bundle file instead
        return None
    try:
        check_part_id(v)
    except UserError as e:
        return str(e)
    return None


def _score(v) -> str | None:
    return None if v is None or 0.0 < v <= 1.0 else f"must be a match score in (0, 1], got {v}"


def _live_rate(v) -> str | None:
    return None if 0 < v <= 10 else f"must be 0 < live_hz <= 10, got {v}"


# one camera; the ``camera`` section and each of ``more_cameras``
_CAMERA = Section(
    {
        "id": Value("str", "cam0", doc="the camera_id that a bundle's views name"),
        "source": Value("str", choices=CAMERA_SOURCES),
        "path": Value("str", "", doc="replay: a simulated set folder; folder: an image file or folder"),
        "loop": Value("bool", True, doc="replay/folder: start again after the last frame"),
        "reconnect_initial_s": Value("number", 1.0, check=positive, doc="first retry delay after a fault"),
        "reconnect_max_s": Value("number", 30.0, check=positive, doc="retry delay cap (doubles up to it)"),
        "depthai": Section(
            {
                "device": Value("str", "", doc="device id or IP; empty = first found"),
                "socket": Value("str", "CAM_A", doc="dai.CameraBoardSocket name"),
                "width": Value("int", 1920, check=positive, doc="px"),
                "height": Value("int", 1080, check=positive, doc="px"),
                "fps": Value("number", 10.0, check=positive),
                "focus": Value("int", None, check=_byte, doc="manual lens position 0..255; null = auto"),
                "exposure_us": Value("int", None, check=positive, doc="manual exposure (with iso); null = auto"),
                "iso": Value("int", 400, check=positive, doc="sensor gain as ISO 100..1600"),
                "search_timeout_ms": Value("int", 2000, check=positive, doc="how long one connect try looks"),
            },
            optional=True,
        ),
    }
)


SCHEMA = Section(
    {
        "modbus": Section(
            {
                "host": Value("str", "127.0.0.1", doc="TCP bind address: the cell network's interface address (0.0.0.0 = all)"),
                "port": Value("int", 502, check=_port, doc="TCP port (502 needs CAP_NET_BIND_SERVICE)"),
                "unit_id": Value("int", 1, check=_unit, doc="the unit id answered; requests for others get no answer"),
                "accept_unit_ids": ListOf(Value("int", check=_unit), default=lambda: [255],
                                          doc="further unit ids answered beside unit_id (255: the TCP guide's id of a "
                                              "device addressed by IP, many masters' default); [] = unit_id only"),
                "write_allow": ListOf(Value("str", check=_network), default=lambda: ["127.0.0.1", "::1"],
                                      doc="addresses/networks that may write (the PLC); also the unit's IPAddressAllow="),
                "read_allow": ListOf(Value("str", check=_network), default=list,
                                     doc="further addresses/networks that may connect read-only (HMI); 0.0.0.0/0 = any IPv4"),
                "max_connections": Value("int", 16, check=_connections,
                                         doc="open TCP connections; at the limit the oldest unused one is closed"),
                "max_connections_per_source": Value("int", 4, check=_connections,
                                                    doc="open TCP connections from one address; beyond, its own least used one is closed"),
                "idle_timeout_s": Value("number", 60.0, check=positive, doc="a connection without a request for this long is closed"),
                "word_order": Value("str", "big", choices=WORD_ORDERS, doc="32-bit values: big = high word first"),
                "rtu": Section(
                    {
                        "port": Value("str", doc="serial device, e.g. /dev/ttyUSB0"),
                        "baudrate": Value("int", 19200, check=positive),
                        "parity": Value("str", "N", choices=("N", "E", "O")),
                        "stopbits": Value("int", 1, choices=(1, 2)),
                        "unit_id": Value("int", 1, check=_rtu_unit),
                    },
                    optional=True,
                    none_if_absent=True,
                    doc="Modbus RTU on a serial line, served beside TCP (same registers)",
                ),
            },
            optional=True,
        ),
        "camera": _CAMERA,
        "more_cameras": ListOf(_CAMERA, default=list,
                               doc="further cameras (each with its id) that see the part at the same trigger: a bundle "
                                   "whose views name different cameras grabs one frame from each"),
        "recipes": ListOf(
            Section(
                {
                    "number": Value("int", check=_recipe_number, doc="the PLC's RECIPE value"),
                    "bundle": Value("str", "", doc="part bundle file (.pinb); or part:"),
                    "part": Value("str", "", check=_part_id,
                                  doc="part id: its active version in the bundle store (pinspect bundle activate)"),
                    "min_score": Value("number", None, check=_score,
                                       doc="minimum match score 0..1 for this recipe; null = the bundle's own (search.min_score)"),
                }
            ),
            default=list,
        ),
        "bundles": Section(
            {
                "trusted_keys": ListOf(Value("str", check=_public_key), default=list,
                                       doc="ed25519 public keys (hex); every bundle must be signed by one of them"),
                "allow_unsigned": Value("bool", False, doc="lab only: accept bundles without a signature (a signature "
                                        "present is still checked); logged as a warning at start"),
                "keep_versions": Value("int", 3, check=positive, doc="installed versions kept per part (the active one always)"),
            },
            optional=True,
            doc="the bundle store under state.dir/bundles (pinspect bundle ...)",
        ),
        "startup_recipe": Value("int", 0, doc="recipe loaded at start; 0 = none (the PLC loads one)"),
        "timeouts": Section(
            {
                "grab_s": Value("number", 2.0, check=positive, doc="trigger -> exposed frame"),
                "inspect_s": Value("number", 2.0, check=positive, doc="frame -> result"),
                "recipe_load_s": Value("number", 30.0, check=positive, doc="bundle read + inspector set-up"),
            },
            optional=True,
        ),
        "teach": Section(
            {
                "max_offset_mm": Value("number", 1.0, check=positive,
                                       doc="a taught reference lies at most this far from the bundle's nominal grasp (finger plane)"),
                "max_offset_deg": Value("number", 2.0, check=positive, doc="and is turned at most this much from it"),
            },
            optional=True,
            doc="TEACH_REFERENCE beyond these is refused: ERROR_CODE 12, the previous reference stays",
        ),
        "heartbeat_ms": Value("int", 250, check=positive, doc="HEARTBEAT +1 period"),
        "web": Section(
            {
                "enabled": Value("bool", True, doc="serve the commissioning page and /metrics"),
                "host": Value("str", "127.0.0.1", check=_address, doc="bind address; 127.0.0.1 = this box only (an SSH tunnel)"),
                "port": Value("int", 8080, check=_port, doc="HTTP port"),
                "history": Value("int", 50, check=_history, doc="results listed on the page (the last N)"),
                "live_hz": Value("number", 2.0, check=_live_rate, doc="live-view frames per second at most, all viewers together"),
                "actions": Value("bool", False, doc="show trigger, teach and recipe-load buttons (each request needs the token)"),
                "token": Value("str", "", doc="the actions' bearer token, at least 16 characters; keep the file mode 0600"),
                "max_connections": Value("int", 32, check=_connections,
                                         doc="open page connections at most (all sources); a newcomer beyond is closed"),
                "max_connections_per_source": Value("int", 8, check=_connections, doc="and at most this many from one address"),
                "idle_timeout_s": Value("number", 20.0, check=_web_idle,
                                        doc="a page connection that sends nothing this long is closed (keep it above the 10 s long poll)"),
            },
            optional=True,
            doc="the page is read-only unless actions: true and a token is set",
        ),
        "state": Section(
            {
                "dir": Value("str", "/var/lib/pinspect", doc="teach references, last result, rejected frames"),
                "keep_rejected": Value("bool", True, doc="keep each reject: frame, overlay and result (state.dir/rejected)"),
                "rejected_max_files": Value("int", 200, check=positive, doc="keep the newest N"),
                "rejected_max_mb": Value("number", 500.0, check=non_negative, doc="and at most this many MB"),
            },
            optional=True,
        ),
    }
)


def load_config(path: str | Path) -> dict:
    """Read and validate the device config; resolve relative paths; raises ``ConfigError`` (one line)."""
    path = Path(path)
    cfg = cs.load(path, SCHEMA)
    base = path.resolve().parent

    def resolve(p: str) -> str:
        return str((base / p)) if p and not Path(p).is_absolute() else p

    ids = set()
    for where, cam in _cameras(cfg):
        if cam["source"] in ("replay", "folder") and not cam["path"]:
            raise ConfigError(f"{path}: {where}.path: required for the {cam['source']} source")
        if cam["id"] in ids:
            raise ConfigError(f"{path}: {where}.id: camera '{cam['id']}' is listed twice")
        ids.add(cam["id"])
        cam["path"] = resolve(cam["path"])
    cam = cfg["camera"]
    seen = set()
    for i, r in enumerate(cfg["recipes"]):
        if r["number"] in seen:
            raise ConfigError(f"{path}: recipes[{i}].number: recipe {r['number']} is listed twice")
        seen.add(r["number"])
        if bool(r["bundle"]) == bool(r["part"]):
            raise ConfigError(f"{path}: recipes[{i}]: give exactly one of bundle (a file) or part (from the bundle store)")
        r["bundle"] = resolve(r["bundle"])
    if cfg["startup_recipe"] and cfg["startup_recipe"] not in seen:
        raise ConfigError(f"{path}: startup_recipe: {cfg['startup_recipe']} is not in recipes")
    if cam["reconnect_max_s"] < cam["reconnect_initial_s"]:
        raise ConfigError(f"{path}: camera.reconnect_max_s: must be >= reconnect_initial_s")
    web = cfg["web"]
    if web["actions"] and len(web["token"]) < MIN_TOKEN_CHARS:
        raise ConfigError(f"{path}: web.token: actions: true needs a token of at least {MIN_TOKEN_CHARS} characters")
    if web["enabled"] and web["port"] == cfg["modbus"]["port"] and web["host"] in (cfg["modbus"]["host"], "0.0.0.0"):
        raise ConfigError(f"{path}: web.port: {web['port']} is the Modbus port")
    cfg["state"]["dir"] = resolve(cfg["state"]["dir"])
    cfg["source"] = str(path)
    return cfg


def _cameras(cfg: dict) -> list[tuple[str, dict]]:
    """(key, section) of every camera: ``camera`` and each of ``more_cameras``."""
    return [("camera", cfg["camera"])] + [(f"more_cameras[{i}]", c) for i, c in enumerate(cfg["more_cameras"])]


def check_files(cfg: dict) -> None:
    """``ConfigError`` for the first file a loaded config names that does not exist (a recipe's bundle, a file
    camera's frames): the daemon starts without them, as a state the PLC sees; ``--validate-config`` says so."""
    for i, r in enumerate(cfg["recipes"]):
        if r["bundle"] and not Path(r["bundle"]).is_file():
            raise ConfigError(f"{cfg['source']}: recipes[{i}].bundle: {r['bundle']}: no such file")
    for where, cam in _cameras(cfg):
        path = Path(cam["path"])
        if cam["source"] == "replay" and not path.is_dir() or cam["source"] == "folder" and not path.exists():
            kind = "folder" if cam["source"] == "replay" else "file or folder"
            raise ConfigError(f"{cfg['source']}: {where}.path: {cam['path']}: no such {kind}")
