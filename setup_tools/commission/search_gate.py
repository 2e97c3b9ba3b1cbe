"""The score under which the device runs its whole-pin second search, learned from the cell's good parts.

The matcher's threshold (``MatchParameters.second_search_below``) is the set-up look's: right poses
score >= 0.98 there.  Under the cell's own look right poses may score 0.80-0.99, and the second search
then runs on most frames for nothing (a DE-9 under a held-out look: 40 % of frames).  On the
commissioning frames (straight parts, each found) the commissioned bundle inspects each frame twice, as
the device would with the second search (and the second start) on every frame and on none.  It rescues
a frame where its answer accepts the straight part the other rejects; it betters (worsens) one where its
answer reads the pins straighter (less straight) by more than ``BETTER_MM``.  It is needed on the frames it
rescues, and on those it betters only where it betters more frames than it worsens: otherwise the two
searches are two optima of one fit and the device's choice between them (by score) is a coin toss (a
radial capacitor under a held-out look, 50 frames: 2 bettered, 3 worsened, by 0.01-0.05 mm).  The
learned threshold sits ``GATE_MARGIN`` under the lowest first-search score of the frames that do not need
it, above every first score of one that does, and never above the matcher's own (lowered only).  Judged
on the answer, not on the search's own pose: the polish after it absorbs most of what a second search
moves (the capacitor: moved 0.08-0.29 mm before the polish on 14 of 40 frames; a threshold from those
moves ran it on 64 % of the cell's frames, one from the answers on none, with the same poses and
decisions on 150 straight and 60 bent parts).
"""

from __future__ import annotations

import numpy as np

from service.bundle.archive import Bundle
from service.vision.match_parameters import DEFAULT
from service.vision.pipeline import Inspector
from service.vision.result import InspectionResult
from setup_tools.commission.frames import Frame

GATE_MARGIN = 0.02  # the learned threshold sits this far below the good parts' lowest first-search score
BETTER_MM = 0.01  # a second search was needed where its answer read the straight pins straighter by this (the pose goal's mean)
NEVER, ALWAYS = 0.0, 1.01  # second_search_below: no second search (nor second start); one on every frame


def learn_second_search(bundle: Bundle, frames: list[Frame]) -> tuple[float | None, dict]:
    """(the threshold to write, or None where the matcher's own stays; its figures for the report).

    None for a part searched with its whole pins first (its second search runs only when nothing is
    found) and where the good parts' scores leave no room under the matcher's own threshold."""
    never, always = (Inspector(bundle.with_search(second_search_below=g)) for g in (NEVER, ALWAYS))
    if never.model.whole_pins_first:
        return None, {"rule": "not used: the part is searched with its whole pins first"}
    kept, rescued, bettered, worsened = [], [], [], 0
    for f in frames:
        first = never.model.first_search(never.model.prepare(f.images[0]))
        a, b = never.inspect(f.images[0]), always.inspect(f.images[0])
        if not first.found or a.g_T_obj is None:
            continue
        gain = _gain(b, a)
        (rescued if gain == np.inf else bettered if gain > BETTER_MM else kept).append(first.score)
        worsened += gain < -BETTER_MM
    if len(bettered) <= worsened:  # two optima, not a rescue: the frames it betters need it no more than the rest
        kept, bettered = kept + bettered, []
    needed = rescued + bettered
    figures = {"frames": len(kept) + len(needed), "second_search_needed": len(needed),
               "second_search_worsened": worsened,
               "first_score_min": round(min(kept), 4) if kept else None,
               "first_score_median": round(float(np.median(kept)), 4) if kept else None}
    if not kept:
        return None, {**figures, "rule": "kept: no frame's first search held"}
    gate = min(kept) - GATE_MARGIN
    if needed:
        gate = max(gate, max(needed) + GATE_MARGIN / 4)
    if gate >= DEFAULT.second_search_below:
        return None, {**figures, "rule": "kept: the good parts score like the set-up's"}
    return round(float(gate), 4), {**figures, "rule": f"{GATE_MARGIN:g} under the good parts' lowest first-search score"}


def _gain(b: InspectionResult, a: InspectionResult) -> float:
    """How much better ``b`` is than ``a`` for a straight part (mm its worst pin reads straighter; +inf where
    only ``b`` accepts it, -inf where only ``a`` does)."""
    if a.accept != b.accept:
        return np.inf if b.accept else -np.inf
    return _worst_reading(a) - _worst_reading(b)


def _worst_reading(r: InspectionResult) -> float:
    """The largest tip deviation read on the observable pins (mm; infinite where none was read)."""
    read = [p.tip_deviation_mm for p in r.pins if p.observable and p.tip_deviation_mm is not None]
    return max(read) if read else float("inf")
