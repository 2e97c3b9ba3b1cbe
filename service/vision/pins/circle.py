"""The tip in its hole: each pin's tip deviation as a vector in the board plane, from every view's measurement.

One view measures the tip's deviation only across its line of sight (``metric.measure_pins``: a signed
length along ``metric.deviation_directions``).  Views whose lines of sight differ measure it along
different directions of the plane perpendicular to the pin (the board plane for a lead that goes
straight into its hole); with two well-separated directions the deviation vector ``d`` in that plane
is the solution of ``n_k . d = s_k``.  A pin passes when ``|d|`` is at most its allowed deviation
(hole clearance) minus the guard band: one physical rule, a circle, whatever the bend's direction.

The guard band of the vector is what the views' own guard bands (each the uncertainty of its ``s_k``)
can make of ``|d|`` at worst through the same solution (``vector_bound``): with two views 90 deg
apart it is the root sum of squares, with closer views it grows as 1 / sin of their angle.
"""

from __future__ import annotations

import itertools

import numpy as np

MIN_SEPARATION_DEG = 20.0  # two views' directions closer than this (or than 180 - it) measure one component only


def _plane(axis: np.ndarray) -> np.ndarray:
    """(2, 3) orthonormal basis of the plane perpendicular to ``axis``."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    ref = np.eye(3)[int(np.argmin(np.abs(a)))]
    e0 = ref - (ref @ a) * a
    e0 /= np.linalg.norm(e0)
    return np.stack([e0, np.cross(a, e0)])


def _system(directions: np.ndarray, axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(A (V, 2): the views' directions in the plane's basis, basis (2, 3))."""
    basis = _plane(axis)
    return np.asarray(directions, dtype=np.float64) @ basis.T, basis


def separation_deg(directions: np.ndarray, axis: np.ndarray) -> float:
    """The largest angle (0..90 deg) between two of the views' measuring directions in the pin's plane."""
    a, _ = _system(directions, axis)
    a = a / np.maximum(np.linalg.norm(a, axis=1, keepdims=True), 1e-12)
    best = 0.0
    for i, j in itertools.combinations(range(len(a)), 2):
        best = max(best, float(np.degrees(np.arcsin(min(1.0, abs(a[i, 0] * a[j, 1] - a[i, 1] * a[j, 0]))))))
    return best


def deviation_vector(directions: np.ndarray, signed_mm: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """(3,) the tip's deviation vector, object frame, mm, perpendicular to the pin ``axis``: least squares of
    ``directions[k] . d = signed_mm[k]`` over the views that measured it (``signed_mm`` NaN: not measured).
    Views that see one direction only give the least-norm vector along it (the rest is not observable)."""
    s = np.asarray(signed_mm, dtype=np.float64)
    seen = np.isfinite(s)
    a, basis = _system(np.asarray(directions)[seen], axis)
    if not seen.any():
        return np.full(3, np.nan)
    d2 = np.linalg.lstsq(a, s[seen], rcond=None)[0] if separation_deg(np.asarray(directions)[seen], axis) >= MIN_SEPARATION_DEG \
        else np.linalg.pinv(a, rcond=0.5) @ s[seen]
    return d2 @ basis


def vector_bound(directions: np.ndarray, bounds_mm: np.ndarray, axis: np.ndarray) -> float:
    """The most ``|d|`` can be off when each view's signed measurement is off by up to ``bounds_mm[k]``
    (the worst corner of the error box through the same solution), mm."""
    b = np.asarray(bounds_mm, dtype=np.float64)
    worst = 0.0
    for signs in itertools.product((-1.0, 1.0), repeat=len(b)):
        worst = max(worst, float(np.linalg.norm(deviation_vector(directions, b * np.asarray(signs), axis))))
    return worst
