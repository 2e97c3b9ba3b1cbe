"""The Modbus register map (DESIGN.md: "Modbus TCP interface"), declared once, with its encoding.

Holding registers, 0-based protocol addresses (a master that counts from 1, such
as ``mbpoll`` without ``-0``, must add one).  The PLC block (0-4) is the only
writable one; the device block (100-165) is also readable with function code 4.

32-bit values (float32, u32, int32) take two registers; their word order is
configurable (``big``: most significant word first, the default; ``little``:
least significant word first).  Bytes inside a register are always big-endian
(Modbus).  This module is pure Python: the daemon, the PLC simulator and the
tests share it, and nothing here imports pymodbus.

The correction (DX_MM .. DTHETA_DEG, DZ_MM, TILT_RX_DEG, TILT_RY_DEG) is one motion of the TCP in
the TCP frame: the robot inserts at ``base_T_tcp_ins @ Trans(dx, dy, dz) @ Rot_z(dtheta) @
Rot_y(ry) @ Rot_x(rx)`` (Z-Y'-X'' Euler angles, KUKA's A, B, C; a 4-axis robot applies dx, dy,
dtheta, the only non-zero ones with one view).  It is published wherever a pose was measured
(ACCEPT, PIN_DEFECT, POSE_OUT_OF_RANGE, TILTED); for every other RESULT_CODE all of it is 0.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import IntEnum, IntFlag

PLC_BLOCK = (0, 5)  # [start, end): written by the PLC
DEVICE_BLOCK = (100, 166)  # [start, end): written only by the device
TEST_F32_VALUE = 1.0
TEST_U32_VALUE = 0x01020304
PIN_BITMAP_PINS = 128  # PIN_OK bitmap capacity (8 registers x 16 bits)
WORD_ORDERS = ("big", "little")


class Control(IntFlag):
    """CONTROL (address 0) bits, written by the PLC; every command acts on the rising edge."""

    TRIGGER = 1 << 0
    RESULT_ACK = 1 << 1
    RECIPE_LOAD = 1 << 2
    CLEAR_ERROR = 1 << 3
    TEACH_REFERENCE = 1 << 4


class Status(IntFlag):
    """STATUS (address 100) bits, written by the device."""

    READY = 1 << 0
    TRIGGER_ACK = 1 << 1
    BUSY = 1 << 2
    RESULT_VALID = 1 << 3
    DONE_TOGGLE = 1 << 4
    ACCEPT = 1 << 5
    ERROR = 1 << 6
    RECIPE_DONE = 1 << 7
    RECIPE_FAILED = 1 << 8
    ONLINE = 1 << 9
    CAMERA_OK = 1 << 10
    MISSED_TRIGGER = 1 << 11
    TEACH_DONE = 1 << 12
    ACQUIRED = 1 << 13  # the cycle's frame is exposed: the robot may move; cleared when TRIGGER falls or at the next command
    VIEW_DONE = 1 << 14  # a non-final view is measured (VIEW_ECHO names it): the robot may present the next


class ErrorCode(IntEnum):
    """ERROR_CODE (address 101): why ERROR is set; stays until CLEAR_ERROR (stable: PLC programs use it)."""

    NONE = 0
    CAMERA_FAULT = 1  # no camera / camera lost / camera package missing
    GRAB_TIMEOUT = 2  # no frame exposed after the trigger within timeouts.grab_s
    INSPECT_TIMEOUT = 3  # inspection took longer than timeouts.inspect_s
    NO_RECIPE = 4  # trigger or teach without a loaded recipe
    RECIPE_UNKNOWN = 5  # RECIPE number not in the config's recipe list
    BUNDLE_INVALID = 6  # bundle missing, corrupt or refused; the previous recipe keeps serving
    DEVICE_BUSY = 7  # a command arrived while BUSY (also sets MISSED_TRIGGER for triggers)
    TEACH_FAILED = 8  # teach cycle found no pose
    INSPECTION_ERROR = 9  # the inspector raised (a bug or a bundle it cannot use)
    BAD_FRAME = 10  # the camera delivered an unreadable or wrongly shaped frame
    STATE_WRITE_FAILED = 11  # the state directory could not be written (teach reference lost)
    TEACH_OUT_OF_RANGE = 12  # the taught pose lies farther from the nominal grasp than teach.max_offset_*; old reference kept
    INSPECTOR_BEHIND = 13  # an inspection overran its timeout and its thread still runs (READY off meanwhile)
    VIEW_SEQUENCE = 14  # a trigger presented a view out of order (one missing): the part is rejected, VIEW_MISSING


@dataclass(frozen=True)
class Field:
    """One named value of the map: ``kind`` u16 | i16 | u32 | i32 | f32 | bits; value = raw * scale."""

    name: str
    address: int
    kind: str
    scale: float = 1.0
    unit: str = ""
    doc: str = ""

    @property
    def count(self) -> int:
        return {"u16": 1, "i16": 1, "u32": 2, "i32": 2, "f32": 2}.get(self.kind, 1)


_F = Field
FIELDS: tuple[Field, ...] = (
    _F("CONTROL", 0, "u16", doc="PLC command bits (Control)"),
    _F("RECIPE", 1, "u16", doc="recipe number to load on RECIPE_LOAD"),
    _F("CYCLE_TAG", 2, "u32", doc="PLC's tag, latched at TRIGGER and echoed with the result"),
    _F("VIEW", 4, "u16", doc="the view the robot presents with this TRIGGER, 0-based (recipes with several views)"),
    _F("STATUS", 100, "u16", doc="device state bits (Status)"),
    _F("ERROR_CODE", 101, "u16", doc="ErrorCode, why ERROR is set; stays until CLEAR_ERROR"),
    _F("ACTIVE_RECIPE", 102, "u16", doc="recipe in use; 0 = none"),
    _F("HEARTBEAT", 103, "u16", doc="+1 every heartbeat period (250 ms), wraps"),
    _F("ACQ_ID", 104, "u16", doc="frames acquired, wraps"),
    _F("RESULT_ID", 105, "u16", doc="results published, wraps"),
    _F("RESULT_CODE", 106, "u16", doc="ResultCode, why a part is rejected (0 = accept)"),
    _F("FAILED_PIN_COUNT", 107, "u16"),
    _F("CYCLE_MS", 108, "u16", unit="ms", doc="trigger -> result, saturates at 65535"),
    _F("VIEWS_EXPECTED", 109, "u16", doc="views the PLC presents per part, one TRIGGER each (1: one trigger per part, "
                                         "also for views of several cameras seen at once)"),
    _F("DX_MM", 110, "f32", unit="mm", doc="correction in the TCP frame, for accept, pin defect, pose out of range "
                                             "and tilted; 0 for every other code"),
    _F("DY_MM", 112, "f32", unit="mm", doc="as DX_MM"),
    _F("DTHETA_DEG", 114, "f32", unit="deg", doc="the correction's turn about the TCP z axis, applied after dx, dy, dz "
                                                 "and before ry, rx (Rot_z @ Rot_y @ Rot_x)"),
    _F("MATCH_SCORE", 116, "f32", doc="0..1"),
    _F("WORST_PIN", 118, "f32", doc="worst checked pin: measured tip deviation / (allowed deviation - guard band), "
                                     "> 1 rejects; 1000 when a checked pin is not observable or its accept limit is "
                                     "not positive; 0 without pins measured (no pose)"),
    _F("CYCLE_TAG_ECHO", 120, "u32"),
    _F("DX_I16", 122, "i16", scale=0.01, unit="mm", doc="for 16-bit-only masters, saturates"),
    _F("DY_I16", 123, "i16", scale=0.01, unit="mm"),
    _F("DTHETA_I16", 124, "i16", scale=0.01, unit="deg"),
    _F("DX_I32", 126, "i32", scale=0.001, unit="mm"),
    _F("DY_I32", 128, "i32", scale=0.001, unit="mm"),
    _F("DTHETA_I32", 130, "i32", scale=0.001, unit="deg"),
    _F("TEST_F32", 132, "f32", doc="always 1.0: lets the integrator check the word order"),
    _F("TEST_U32", 134, "u32", doc="always 0x01020304"),
    *(_F(f"PIN_OK_{i}", 140 + i, "bits", doc=f"pins {16 * i}..{16 * i + 15}, bit = pin index % 16: checked and "
                                               "straight (0 for a pin not checked: see PIN_CHECKED)") for i in range(8)),
    _F("VIEW_ECHO", 148, "u16", doc="the view VIEW_DONE or the result answers"),
    _F("TILT_DEG", 150, "f32", unit="deg", doc="measured tilt out of the grasp plane (several views; 0 with one)"),
    _F("TILT_RX_DEG", 152, "f32", unit="deg", doc="the correction's turn about the TCP x axis, applied last "
                                                  "(6-axis robots; several views, 0 with one)"),
    _F("TILT_RY_DEG", 154, "f32", unit="deg", doc="the correction's turn about the TCP y axis, after DTHETA, before rx"),
    _F("DZ_MM", 156, "f32", unit="mm", doc="the correction's shift along the TCP z axis (several views; 0 with one)"),
    *(_F(f"PIN_CHECKED_{i}", 158 + i, "bits", doc=f"pins {16 * i}..{16 * i + 15}: 1 = inspected this cycle, 0 = "
                                                  "excluded at set-up or no pins measured") for i in range(8)),
)
BY_NAME = {f.name: f for f in FIELDS}


def _words(data: bytes, word_order: str) -> list[int]:
    hi, lo = struct.unpack(">HH", data)
    return [hi, lo] if word_order == "big" else [lo, hi]


def _bytes(regs, word_order: str) -> bytes:
    a, b = int(regs[0]), int(regs[1])
    return struct.pack(">HH", a, b) if word_order == "big" else struct.pack(">HH", b, a)


def encode(f: Field, value: float, word_order: str = "big") -> list[int]:
    """Engineering value (in ``f.unit``) -> register words; integers are rounded and saturated."""
    if f.kind == "f32":
        return _words(struct.pack(">f", value), word_order)
    raw = round(value / f.scale)
    if f.kind == "u16" or f.kind == "bits":
        return [min(max(raw, 0), 0xFFFF)]
    if f.kind == "i16":
        return [min(max(raw, -0x8000), 0x7FFF) & 0xFFFF]
    if f.kind == "u32":
        return _words(struct.pack(">I", min(max(raw, 0), 0xFFFFFFFF)), word_order)
    if f.kind == "i32":
        return _words(struct.pack(">i", min(max(raw, -(2**31)), 2**31 - 1)), word_order)
    raise ValueError(f"unknown field kind {f.kind!r}")


def decode(f: Field, regs, word_order: str = "big") -> float | int:
    """Register words (``f.count`` of them) -> engineering value (float for f32 and scaled fields)."""
    if f.kind == "f32":
        return struct.unpack(">f", _bytes(regs, word_order))[0]
    if f.kind in ("u16", "bits"):
        raw = int(regs[0])
    elif f.kind == "i16":
        raw = struct.unpack(">h", struct.pack(">H", int(regs[0])))[0]
    elif f.kind == "u32":
        raw = struct.unpack(">I", _bytes(regs, word_order))[0]
    elif f.kind == "i32":
        raw = struct.unpack(">i", _bytes(regs, word_order))[0]
    else:
        raise ValueError(f"unknown field kind {f.kind!r}")
    return raw if f.scale == 1.0 else raw * f.scale


def read(regs_from_zero, name: str, word_order: str = "big"):
    """Decode field ``name`` from a register list indexed by address (e.g. a full image)."""
    f = BY_NAME[name]
    return decode(f, regs_from_zero[f.address : f.address + f.count], word_order)


def read_block(regs, start: int, name: str, word_order: str = "big"):
    """Decode field ``name`` from ``regs`` read starting at address ``start``."""
    f = BY_NAME[name]
    i = f.address - start
    return decode(f, regs[i : i + f.count], word_order)


def pin_bitmap(bit_by_index: dict[int, bool]) -> list[int]:
    """PIN_OK or PIN_CHECKED registers (8 words) from {pin index: bit}; pins past 127 are not representable."""
    words = [0] * 8
    for index, ok in bit_by_index.items():
        if ok and 0 <= index < PIN_BITMAP_PINS:
            words[index // 16] |= 1 << (index % 16)
    return words


def pins_from_bitmap(words) -> list[int]:
    """Indices of the pins whose PIN_OK bit is set."""
    return [16 * w + b for w, word in enumerate(words) for b in range(16) if int(word) >> b & 1]
