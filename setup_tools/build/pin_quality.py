"""How well a pose would measure the pins: the pin models' own guard band against each pin's allowed deviation.

A pin passes the device's check up to its allowed deviation (hole clearance) minus the guard band
that ``pin_models`` derives from the set-up renders at that pose.  Off the front view that band can
eat the whole clearance (led5mm at left30 with a 0.9 mm hole: accept limit -0.29 mm), and such a
bundle rejects every part by construction.  The guard band here is exactly the bundle's: the
prediction *is* ``build_pin_models`` at the pose, so the build reuses it for the chosen pose.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from service.core.errors import UserError
from setup_tools.build.pin_models import build_pin_models

POOR_ACCEPT_SHARE = 0.5  # an accept limit below this share of the allowed deviation: the check mostly measures its own noise


@dataclass(frozen=True)
class PinQuality:
    """One inspected pin at one pose, mm: allowed tip deviation, guard band, accept limit (the difference)."""

    index: int
    allowed_mm: float
    guard_band_mm: float
    accept_mm: float

    @property
    def poor(self) -> bool:
        return self.accept_mm < POOR_ACCEPT_SHARE * self.allowed_mm

    def text(self) -> str:
        return (f"pin {self.index} guard band {self.guard_band_mm:.3f} mm against its allowed deviation "
                f"{self.allowed_mm:.3f} mm leaves an accept limit of {self.accept_mm:+.3f} mm")

    def to_dict(self) -> dict:
        return {"index": self.index, "allowed_deviation_mm": round(self.allowed_mm, 4),
                "guard_band_mm": round(self.guard_band_mm, 4), "accept_at_most_mm": round(self.accept_mm, 4)}


@dataclass(frozen=True)
class PoseQuality:
    """The inspected pins' quality at one pose; ``models`` is ``build_pin_models``' (pins, inspection) for
    the build to reuse; ``problem`` says why no pin could be measured (then ``pins`` is empty)."""

    pins: tuple = ()
    models: tuple | None = field(default=None, repr=False, compare=False)
    problem: str = ""

    @property
    def poor_pins(self) -> list[PinQuality]:
        return [p for p in self.pins if p.poor]

    @property
    def poor(self) -> bool:
        return not self.pins or bool(self.poor_pins)

    @property
    def guard_band_mm(self) -> float | None:
        return max(p.guard_band_mm for p in self.pins) if self.pins else None

    @property
    def accept_share(self) -> float:
        """Worst pin's accept limit over its allowed deviation (1 = no guard band; -inf: nothing measured)."""
        return min(p.accept_mm / p.allowed_mm for p in self.pins) if self.pins else float("-inf")

    @property
    def worst(self) -> PinQuality | None:
        return min(self.pins, key=lambda p: p.accept_mm / p.allowed_mm) if self.pins else None

    def to_dict(self) -> dict:
        return {"guard_band_mm": None if self.guard_band_mm is None else round(self.guard_band_mm, 4),
                "accept_share": None if not self.pins else round(self.accept_share, 4), "poor": self.poor,
                "poor_pins": [p.index for p in self.poor_pins], "problem": self.problem,
                "pins": [p.to_dict() for p in self.pins]}


def predict_quality(part, cell, pose, grasp, pins: list[dict], renderer) -> PoseQuality:
    """The pin models at ``pose`` (``pins``: with their ``inspect`` flags) and what their guard band leaves of
    each inspected pin's allowed deviation.  A pose where no pin can be measured is a value, not an error."""
    try:
        models = build_pin_models(part, cell, pose, grasp, pins, renderer)
    except UserError as e:
        return PoseQuality(problem=str(e))
    accept = models[1]["cutoffs"]["metric"]["accept_at_most_mm"]
    quality = tuple(PinQuality(p["index"], float(p["allowed_deviation_mm"]),
                               float(p["allowed_deviation_mm"] - accept[str(p["index"])]), float(accept[str(p["index"])]))
                    for p in models[0] if p.get("inspect", True))
    return PoseQuality(quality, models)
