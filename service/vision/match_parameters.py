"""The matcher's tuning, named in one place (``MatchParameters``).

The defaults are what the README's accuracy and speed tables were measured with; each field says
what it trades.  Nothing here is per part: what depends on the part comes from its bundle.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class MatchParameters:
    # orientation response maps (coarse and mid search)
    orientation_bins: int = 8  # polarity-free orientation bins over 180 degrees
    min_gradient: float = 10.0  # Sobel magnitude (8-bit grey levels) below which a pixel has no direction
    min_points: int = 12  # fewer visible model points than this: no pose
    hidden_tiebreak: float = 0.1  # reward for the share of the model seen: a part must not hide in the fingers
    coarse_candidates: int = 3  # best coarse (template, shift) hypotheses passed to the mid search
    mid_shift_px: int = 2  # the mid search re-scores +-this many level-1 pixels around each candidate
    mid_pad_px: int = 4  # padding of the level-1 response maps
    # the whole-pin second search
    second_search_below: float = 0.97  # right poses score >= 0.98 under noise and blur; below: search with whole pins
    second_search_gain: float = 0.01  # the second search must beat the first's score by this much...
    second_search_loss_weight: float = 5.0  # ...plus this times what it loses on the points both fits share
    # Gauss-Newton refinement (point-to-edge distances along the projected normals)
    iterations: int = 6
    first_search_px: float = 4.0  # edge search of the first iteration; then 4 px, then 2 px
    whole_pin_first_search_px: float = 8.0  # a small angle error moves long lead tips by several pixels
    converged_mm: float = 5e-4  # stop when a step moves less than 0.5 um...
    converged_rad: float = 5e-6  # ...and turns less than 0.3 mdeg
    tukey_sigmas: float = 4.685  # Tukey cut-off in robust sigmas...
    tukey_min_px: float = 0.5  # ...never below this once converging (before: as wide as the edge search)
    min_edge_strength: float = 2.0  # weakest edge (grey levels per px) an edge search accepts
    polarity_reach_px: float = 2.0  # how far from its start an edge counts when a polarity is decided
    polarity_dominance: float = 4.0  # the other polarity must respond this many times stronger to be taken
    # a pin whose points sit far from their edges pulls the pose: it is refitted without
    bent_pin_px: float = 0.4  # median distance that marks a pin as disagreeing...
    bent_pin_ratio: float = 3.0  # ...and times the body's (or the best pin's) distance
    hypotheses_refined: int = 2  # distinct mid-search hypotheses refined; the better fit wins


DEFAULT = MatchParameters()
MAG_THRESHOLD = DEFAULT.min_gradient  # the paper's gradient score counts the same pixels as directed
