"""The score under which the device runs its whole-pin second search, learned from the cell's good parts.

The matcher's threshold (``MatchParameters.second_search_below``) is the set-up look's: right poses
score >= 0.98 there.  Under the cell's own look right poses may score 0.80-0.99, and the second search
then runs on most frames for nothing (a DE-9 under a held-out look: 40 % of frames).  On the
commissioning frames (straight parts, each found) both searches run: where the second search does not
move the pose, the first search's score is a right pose's score in this cell; the learned threshold
sits ``GATE_MARGIN`` under the lowest of them, above every first score the second search did improve,
and never above the matcher's own (lowered only).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from service.bundle.archive import Bundle
from service.vision.match_parameters import DEFAULT
from service.vision.matching import MatchModel
from setup_tools.commission.frames import Frame

GATE_MARGIN = 0.02  # the learned threshold sits this far below the good parts' lowest first-search score
SAME_POSE_MM = 0.005  # the second search "moved" the pose when it moved it more than this (dx or dy) ...
SAME_POSE_DEG = 0.01  # ... or turned it more than this


def learn_second_search(bundle: Bundle, frames: list[Frame]) -> tuple[float | None, dict]:
    """(the threshold to write, or None where the matcher's own stays; its figures for the report).

    None for a part searched with its whole pins first (its second search runs only when nothing is
    found) and where the good parts' scores leave no room under the matcher's own threshold."""
    manifest = {**bundle.manifest, "search": {**bundle.manifest["search"], "second_search_below": None}}
    first = MatchModel(manifest, bundle.arrays)
    if first.whole_pins_first:
        return None, {"rule": "not used: the part is searched with its whole pins first"}
    both = MatchModel(manifest, bundle.arrays, replace(DEFAULT, second_search_below=1.01))
    kept, moved = [], []
    for f in frames:
        frame = first.prepare(f.images[0])
        a, b = first.first_search(frame), both.match(frame)
        if not a.found:
            continue
        same = (abs(a.dx_mm - b.dx_mm) <= SAME_POSE_MM and abs(a.dy_mm - b.dy_mm) <= SAME_POSE_MM
                and abs(a.dtheta_deg - b.dtheta_deg) <= SAME_POSE_DEG)
        (kept if same or not b.found else moved).append(a.score)
    figures = {"frames": len(kept) + len(moved), "second_search_moved": len(moved),
               "first_score_min": round(min(kept), 4) if kept else None,
               "first_score_median": round(float(np.median(kept)), 4) if kept else None}
    if not kept:
        return None, {**figures, "rule": "kept: no frame's first search held"}
    gate = min(kept) - GATE_MARGIN
    if moved:
        gate = max(gate, max(moved) + GATE_MARGIN / 4)
    if gate >= DEFAULT.second_search_below:
        return None, {**figures, "rule": "kept: the good parts score like the set-up's"}
    return round(float(gate), 4), {**figures, "rule": f"{GATE_MARGIN:g} under the good parts' lowest first-search score"}
