"""The frozen result of one inspection cycle: what the PLC adapter publishes and the logs record.

The inspection code fills it; protocol adapters (Modbus) only read it.  Every
failure is a reject (``accept`` False) with a ``ResultCode`` (DESIGN: Modbus map).

What the correction holds, for every code (one rule): where a pose of the part was measured
(ACCEPT, PIN_DEFECT, POSE_OUT_OF_RANGE, TILTED) the ``correction_*`` fields are the insertion
correction in the TCP frame (``pipeline.planar_correction``), also when the part is rejected; where
none was (every other code) all of them are 0.  The in-hand offset a match measures (grasp frame,
``MatchResult.dx_mm``) is never published.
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
    VIEW_MISSING = 8  # a view of a multi-view recipe missing or out of order: never a silent accept
    TILTED = 9  # the part sits tilted out of the grasp plane beyond the bundle's max_tilt_deg


# WORST_PIN when a checked pin could not be measured (not observable) or its accept limit (limit minus guard
# band) is not positive: the part is no better than its worst pin, so a trend never reads it as a good one
WORST_PIN_UNMEASURED = 1000.0
WORST_PIN_MEASURED_MAX = 999.0  # measured ratios saturate here, below the sentinel


@dataclass(frozen=True)
class PinVerdict:
    """One pin at the refined pose: its scores per method, and whether it passes."""

    index: int
    ok: bool
    observable: bool = True  # False: this pose cannot see the pin (reported, counts as failed)
    checked: bool = True  # False: excluded at set-up (no pose sees it): passes unchecked, PIN_OK and PIN_CHECKED 0
    tip_deviation_mm: float | None = None
    limit_mm: float | None = None
    scores: dict = field(default_factory=dict)


@dataclass(frozen=True)
class InspectionResult:
    """One cycle's answer: pose correction in the TCP frame (mm, deg), score, pins, timings (ms)."""

    code: ResultCode
    correction_dx_mm: float = 0.0  # insertion correction, TCP frame (the module docstring says for which codes)
    correction_dy_mm: float = 0.0
    correction_dtheta_deg: float = 0.0  # about the TCP z axis: atan2 of the correction's rotation (registers.py)
    correction_dz_mm: float = 0.0  # along the TCP z axis (two or more views; 0 with one)
    match_score: float = 0.0
    worst_pin_score: float = 0.0
    pins: tuple[PinVerdict, ...] = ()
    timings_ms: dict = field(default_factory=dict)
    message: str = ""
    g_T_obj: tuple | None = None  # measured in-hand pose, 16 floats row-major (for TEACH_REFERENCE)
    views: int = 1  # views the result combines
    tilt_deg: float = 0.0  # measured tilt out of the grasp plane (two or more views), deg
    correction_rx_deg: float = 0.0  # the correction's turn about the TCP x axis (6-axis robots; registers.py), deg
    correction_ry_deg: float = 0.0  # ... and about its y axis, deg

    @property
    def accept(self) -> bool:
        return self.code == ResultCode.ACCEPT

    @property
    def failed_pins(self) -> tuple[int, ...]:
        return tuple(p.index for p in self.pins if not p.ok)

    @property
    def checked_pins(self) -> tuple[int, ...]:
        return tuple(p.index for p in self.pins if p.checked)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["code"] = int(self.code)
        d["code_name"] = self.code.name.lower()
        d["accept"] = self.accept
        d["failed_pins"] = list(self.failed_pins)
        d["checked_pins"] = list(self.checked_pins)
        return d


def worst_pin(pins, guard_band_mm: float) -> float:
    """WORST_PIN: the worst checked pin's tip deviation over its accept limit (limit minus guard band), > 1
    rejects; ``WORST_PIN_UNMEASURED`` when a checked pin is unobservable or its accept limit is not positive."""
    worst = 0.0
    for p in pins:
        if not p.checked:
            continue
        accept_mm = None if p.limit_mm is None else p.limit_mm - guard_band_mm
        if not p.observable or p.tip_deviation_mm is None or accept_mm is None or accept_mm <= 0:
            return WORST_PIN_UNMEASURED
        worst = max(worst, min(p.tip_deviation_mm / accept_mm, WORST_PIN_MEASURED_MAX))
    return worst
