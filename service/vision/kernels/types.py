"""What both kernels forms (``numpy_form``, ``compiled``) take and return, and the constants they share."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

# Each point's edge is the sample where strength times nearness peaks (a Gaussian of its distance from
# the point, sigma this times the search's reach), located to sub-pixel within that sample.  The
# strongest edge anywhere in the search was taken before: under another look a lead's highlight or the
# crease between a square lead's faces, 3-5 px from a weaker outline, took the points, and the fit
# followed them.  A far edge now reads nearer than it lies (at the 2 px search by about half): it pulls
# the pose less, a near one is located as before.  One view, 30 frames a set, against edce405
# (benchmarks/compare_accuracy.py on the sweep's sets; pose mean / max mm, false rejects):
# LED right60 random looks 0.195 / 1.25, 8 -> 0.145 / 0.61, 5; DE-9 front random 0.092 / 0.33, 21 ->
# 0.058 / 0.12, 6; DE-9 front set-up look 0.0082 / 0.023 -> 0.0056 / 0.016.  Choosing the nearer edge
# but locating it exactly (at its own peak) gained little (0.154 / 0.91, 8; 0.090 / 0.36, 19): the
# lean is what helps; branch experiment/pin-outlines has both.
NEAREST_REACH = 0.5


class FitPoints(NamedTuple):
    """The points of one iteration that are inside the window and off the fingers."""

    keep: np.ndarray  # (n,) positions in the rows passed
    uv: np.ndarray  # (n, 2) pixels, full frame
    grad: np.ndarray  # (n, 2) unit image gradient directions (dark -> bright)
    jac: np.ndarray  # (n, 3) d(grad . uv) / d(dx mm, dy mm, dtheta rad)
    map_u: np.ndarray  # (n, S) float32 profile sample columns, window pixels (empty without a search)
    map_v: np.ndarray


class EdgeStep(NamedTuple):
    found: int  # points whose edge was found
    delta: np.ndarray  # (3,) the Gauss-Newton step
    residual: float  # weighted RMS residual, px
    used: int  # points with a non-zero weight
    r: np.ndarray  # (n,) residual px of every point, NaN where no edge was found


STEPS = np.array([1e-3, 1e-3, 1e-5])  # mm, mm, rad: the numeric derivatives' steps
