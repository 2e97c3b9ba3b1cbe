"""Procedural through-hole parts by stable name (object frame and conventions: ``assembly``).

``make_part("led5mm")`` builds one; headers are parametric, by name
(``header_1xN``, ``header_2xN``, N = 1..40) or ``make_part("header", rows=, cols=)``.
Some parts take options (``lead_lengths_mm`` for the two-lead parts).
"""

from __future__ import annotations

import inspect
import re
from dataclasses import dataclass, replace
from typing import Callable

from service.core.errors import UserError
from setup_tools.cad.mesh import PartMesh
from setup_tools.parts.dsub import dsub9
from setup_tools.parts.header import MAX_COLS, header
from setup_tools.parts.packages import dip8, to92, to220
from setup_tools.parts.radial import cap_radial, led5mm


@dataclass(frozen=True)
class _Entry:
    family: str
    description: str
    build: Callable[..., PartMesh]
    fixed: tuple = ()  # options implied by the name, as (key, value) pairs


_PARTS = {
    "led5mm": _Entry("led", "5 mm LED with flange rim, 2 square leads 25/28 mm on 2.54 mm", led5mm),
    "header_1x4": _Entry("header", "pin header 1x4, 2.54 mm, 3 mm tails", header, (("rows", 1), ("cols", 4))),
    "header_2x5": _Entry("header", "pin header 2x5, 2.54 mm, 3 mm tails", header, (("rows", 2), ("cols", 5))),
    "dsub9": _Entry("dsub", "DE-9 male, vertical, shell on a flange, 9 round tails 3.5 mm", dsub9),
    "to220": _Entry("to220", "TO-220-3 standing, metal tab with hole, 3 shouldered leads 13.5 mm", to220),
    "cap_radial": _Entry("cap_radial", "radial electrolytic 6.3 x 11 mm, 2 round leads 20/15 mm on 2.5 mm", cap_radial),
    "dip8": _Entry("dip", "DIP-8 300 mil, legs as shouldered vertical blades", dip8),
    "to92": _Entry("to92", "TO-92 inline, D-shaped body, 3 square leads 14 mm on 1.27 mm", to92),
}
PART_NAMES = tuple(_PARTS)

_HEADER_NAME = re.compile(r"header_([12])x([1-9][0-9]*)")
_HEADER = _Entry("header", "pin header, 2.54 mm, 3 mm tails", header)


def _lookup(name: str) -> tuple[_Entry, str]:
    """The entry for ``name`` and the name the built part gets (UserError for an unknown name)."""
    if name in _PARTS:
        return _PARTS[name], name
    m = _HEADER_NAME.fullmatch(name)
    if m and int(m[2]) <= MAX_COLS:
        return replace(_HEADER, fixed=(("rows", int(m[1])), ("cols", int(m[2])))), name
    if name == "header":
        return _HEADER, ""
    raise UserError(
        f"unknown part '{name}' (known: {', '.join(PART_NAMES)}; "
        f"also header_1xN / header_2xN for N = 1..{MAX_COLS}, or 'header' with rows= and cols=)"
    )


def make_part(name: str, **options) -> PartMesh:
    """Build the part called ``name`` (``PartMesh.name`` set to it); ``options`` go to its builder."""
    entry, part_name = _lookup(name)
    fixed = dict(entry.fixed)
    signature = inspect.signature(entry.build).parameters.values()
    params = [p for p in signature if p.kind is p.KEYWORD_ONLY and p.name not in fixed]
    accepted = [p.name for p in params]
    unknown = sorted(set(options) - set(accepted))
    if unknown:
        takes = f"options: {', '.join(accepted)}" if accepted else "no options"
        raise UserError(f"part '{name}' has no option {', '.join(unknown)} ({takes})")
    missing = [p.name for p in params if p.default is p.empty and p.name not in options]
    if missing:
        raise UserError(f"part '{name}' needs {' and '.join(f'{m}=' for m in missing)}")
    mesh = entry.build(**fixed, **options)
    return replace(mesh, name=part_name or mesh.name)


def describe_parts() -> list[dict]:
    """One row per name in ``PART_NAMES``: name, family, pins, description, triangles (for ``parts list``)."""
    rows = []
    for name in PART_NAMES:
        entry, mesh = _PARTS[name], make_part(name)
        rows.append(
            {
                "name": name,
                "family": entry.family,
                "pins": mesh.pin_count,
                "description": entry.description,
                "triangles": int(len(mesh.faces)),
            }
        )
    return rows
