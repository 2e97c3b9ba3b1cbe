"""The device configuration (``/etc/pinspect/pinspect.yaml``): schema, loading and path resolution.

Validated on load with ``service.config_schema`` (unknown keys refused, errors
``FILE:LINE: key: problem``); relative paths are taken from the config file's
folder.  The configuration never changes while the daemon runs.
Example with every key: ``deploy/pinspect.example.yaml``.
"""

from __future__ import annotations

import ipaddress
from pathlib import Path

from service import config_schema as cs
from service.bundle.store import check_part_id
from service.config_schema import ConfigError, ListOf, Section, Value, non_negative, positive
from service.errors import UserError
from service.modbus.registers import WORD_ORDERS

DEFAULT_PATH = Path("/etc/pinspect/pinspect.yaml")
CAMERA_SOURCES = ("replay", "folder", "depthai")
MIN_TOKEN_CHARS = 16


def _port(v) -> str | None:  # 0 would be a random port no PLC can find
    return None if 1 <= v <= 65535 else f"must be a TCP port 1..65535, got {v}"


def _unit(v) -> str | None:  # 0 is the broadcast address; 255 is the spec's "unit id not used" for TCP end devices
    return None if 1 <= v <= 255 else f"must be a Modbus unit id 1..255, got {v}"


def _network(v) -> str | None:
    try:
        ipaddress.ip_network(v, strict=False)
    except ValueError:
        return f"must be an IP address or network such as 10.0.0.5 or 10.0.1.0/24, got {v!r}"
    return None


def _rtu_unit(v) -> str | None:
    return None if 1 <= v <= 247 else f"must be a Modbus RTU address 1..247, got {v}"


def _connections(v) -> str | None:
    return None if 1 <= v <= 1024 else f"must be 1..1024 connections, got {v}"


def _recipe_number(v) -> str | None:
    return None if 1 <= v <= 65535 else f"must be a recipe number 1..65535, got {v}"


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


def _address(v) -> str | None:
    try:
        ipaddress.ip_address(v)
    except ValueError:
        return f"must be an IP address such as 127.0.0.1 or 0.0.0.0, got {v!r}"
    return None


def _history(v) -> str | None:
    return None if 1 <= v <= 500 else f"must be 1..500 results, got {v}"


def _live_rate(v) -> str | None:
    return None if 0 < v <= 10 else f"must be 0 < live_hz <= 10, got {v}"


def _byte(v) -> str | None:
    return None if 0 <= v <= 255 else f"must be 0..255, got {v}"


SCHEMA = Section(
    {
        "modbus": Section(
            {
                "host": Value("str", "127.0.0.1", doc="TCP bind address: the cell network's interface address (0.0.0.0 = all)"),
                "port": Value("int", 502, check=_port, doc="TCP port (502 needs CAP_NET_BIND_SERVICE)"),
                "unit_id": Value("int", 1, check=_unit, doc="the unit id answered; requests for others get no answer"),
                "write_allow": ListOf(Value("str", check=_network), default=lambda: ["127.0.0.1", "::1"],
                                      doc="addresses/networks that may write (the PLC); also the unit's IPAddressAllow="),
                "read_allow": ListOf(Value("str", check=_network), default=list,
                                     doc="further addresses/networks that may connect read-only (HMI); 0.0.0.0/0 = any IPv4"),
                "max_connections": Value("int", 16, check=_connections, doc="open TCP connections; at the limit the oldest unused one is closed"),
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
        "camera": Section(
            {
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
        ),
        "recipes": ListOf(
            Section(
                {
                    "number": Value("int", check=_recipe_number, doc="the PLC's RECIPE value"),
                    "bundle": Value("str", "", doc="part bundle file (.pinb); or part:"),
                    "part": Value("str", "", check=_part_id, doc="part id: its active version in the bundle store (pinspect bundle activate)"),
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

    cam = cfg["camera"]
    if cam["source"] in ("replay", "folder") and not cam["path"]:
        raise ConfigError(f"{path}: camera.path: required for the {cam['source']} source")
    cam["path"] = resolve(cam["path"])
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
