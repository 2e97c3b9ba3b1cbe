"""The frozen result of one inspection cycle: what the PLC adapter publishes and the logs record.

The inspection code fills it; protocol adapters (Modbus) only read it.  Every
failure is a reject (``accept`` False) with a ``ResultCode`` (DESIGN: Modbus map).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from enum import IntEnum


class ResultCode(IntEnum):
    """RESULT_CODE register values (stable: PLC programs depend on them)."""

    ACCEPT = 0
    PART_NOT_FOUND = 1
    PIN_DEFECT = 2
    POSE_OUT_OF_RANGE = 3
    TIMEOUT = 4
    CAMERA_FAULT = 5
    NO_RECIPE = 6
    INTERNAL_ERROR = 7  # the inspector raised or answered nonsense: a bug, never reported as "not found"


@dataclass(frozen=True)
class PinVerdict:
    """One pin at the refined pose: its scores per method, and whether it passes."""

    index: int
    ok: bool
    observable: bool = True  # False: this pose cannot see the pin (reported, counts as failed)
    tip_deviation_mm: float | None = None
    limit_mm: float | None = None
    scores: dict = field(default_factory=dict)


@dataclass(frozen=True)
class InspectionResult:
    """One cycle's answer: pose correction in the TCP frame (mm, deg), score, pins, timings (ms)."""

    code: ResultCode
    dx_mm: float = 0.0
    dy_mm: float = 0.0
    dtheta_deg: float = 0.0
    match_score: float = 0.0
    worst_pin_score: float = 0.0
    pins: tuple[PinVerdict, ...] = ()
    timings_ms: dict = field(default_factory=dict)
    message: str = ""
    g_T_obj: tuple | None = None  # measured in-hand pose, 16 floats row-major (for TEACH_REFERENCE)

    @property
    def accept(self) -> bool:
        return self.code == ResultCode.ACCEPT

    @property
    def failed_pins(self) -> tuple[int, ...]:
        return tuple(p.index for p in self.pins if not p.ok)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["code"] = int(self.code)
        d["code_name"] = self.code.name.lower()
        d["accept"] = self.accept
        d["failed_pins"] = list(self.failed_pins)
        return d
