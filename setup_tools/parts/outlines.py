"""2-D outlines (mm) for extruded parts and their triangulation.

Outlines are (N, 2) float64 arrays of polygon corners, counter-clockwise, not
closed (the last corner connects back to the first).  The triangulation is ear
clipping with holes bridged into the outline, enough for the few dozen corners
of a package outline (a D-Sub shell, a TO-220 tab with its hole).
"""

from __future__ import annotations

import numpy as np

_EPS = 1e-12


def signed_area(outline: np.ndarray) -> float:
    """Shoelace area, positive for a counter-clockwise outline."""
    x, y = np.asarray(outline, dtype=np.float64).T
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def circle(radius: float, segments: int, *, center=(0.0, 0.0)) -> np.ndarray:
    """Regular ``segments``-gon inscribed in the circle, first corner at angle 0 (on +x)."""
    if radius <= 0 or segments < 3:
        raise ValueError(f"circle needs radius > 0 and segments >= 3, got {radius}, {segments}")
    t = np.arange(segments) * (2 * np.pi / segments)
    return np.column_stack([np.cos(t), np.sin(t)]) * radius + np.asarray(center, dtype=np.float64)


def rectangle(lo, hi) -> np.ndarray:
    """Axis-aligned rectangle from corner ``lo`` (2,) to ``hi`` (2,)."""
    (x0, y0), (x1, y1) = lo, hi
    if not (x1 > x0 and y1 > y0):
        raise ValueError(f"rectangle needs hi > lo, got lo={lo}, hi={hi}")
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float64)


def arc(center, radius: float, start_deg: float, end_deg: float, steps: int) -> np.ndarray:
    """``steps + 1`` points on a circular arc from ``start_deg`` to ``end_deg`` (either sense)."""
    t = np.radians(np.linspace(start_deg, end_deg, steps + 1))
    return np.column_stack([np.cos(t), np.sin(t)]) * radius + np.asarray(center, dtype=np.float64)


def inset(outline: np.ndarray, distance: float) -> np.ndarray:
    """A convex counter-clockwise outline with every edge moved ``distance`` inwards."""
    p = np.asarray(outline, dtype=np.float64)
    d = np.roll(p, -1, axis=0) - p
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    left = np.column_stack([-d[:, 1], d[:, 0]])
    q = p + distance * left  # a point on each moved edge line
    # Corner i is where moved edge i-1 meets moved edge i.
    qa, da = np.roll(q, 1, axis=0), np.roll(d, 1, axis=0)
    cross = da[:, 0] * d[:, 1] - da[:, 1] * d[:, 0]
    if np.any(np.abs(cross) < _EPS):
        raise ValueError("inset: outline has parallel consecutive edges")
    w = q - qa
    s = (w[:, 0] * d[:, 1] - w[:, 1] * d[:, 0]) / cross
    return qa + s[:, None] * da


def rounded(outline: np.ndarray, radius: float, *, steps_per_corner: int) -> np.ndarray:
    """A convex counter-clockwise outline with each corner replaced by a tangent arc of ``radius``."""
    p = np.asarray(outline, dtype=np.float64)
    out = []
    for prev, corner, nxt in zip(np.roll(p, 1, axis=0), p, np.roll(p, -1, axis=0)):
        d_in = (corner - prev) / np.linalg.norm(corner - prev)
        d_out = (nxt - corner) / np.linalg.norm(nxt - corner)
        turn = np.arctan2(d_in[0] * d_out[1] - d_in[1] * d_out[0], d_in @ d_out)
        if turn <= 0:
            raise ValueError("rounded: outline must be convex and counter-clockwise")
        start = corner - d_in * radius * np.tan(turn / 2)
        center = start + radius * np.array([-d_in[1], d_in[0]])
        a0 = np.degrees(np.arctan2(*(start - center)[::-1]))
        out.append(arc(center, radius, a0, a0 + np.degrees(turn), steps_per_corner))
    return np.concatenate(out)


def clip(outline: np.ndarray, *, point, normal) -> np.ndarray:
    """The part of a convex outline where ``(p - point) . normal <= 0`` (cut corners added)."""
    p = np.asarray(outline, dtype=np.float64)
    s = (p - np.asarray(point, dtype=np.float64)) @ np.asarray(normal, dtype=np.float64)
    out = []
    for i in range(len(p)):
        j = (i + 1) % len(p)
        if s[i] <= 0:
            out.append(p[i])
        if (s[i] < 0 < s[j]) or (s[j] < 0 < s[i]):
            out.append(p[i] + (p[j] - p[i]) * (s[i] / (s[i] - s[j])))
    if len(out) < 3:
        raise ValueError("clip: nothing of the outline is left")
    return np.array(out)


def triangulate(outline: np.ndarray, holes=()) -> np.ndarray:
    """(T, 3) counter-clockwise triangles covering ``outline`` minus ``holes``.

    Indices refer to the points of ``outline`` followed by those of each hole, in
    the order given.  Holes may be given in either orientation; they must lie
    strictly inside the outline and not touch each other.
    """
    loops = [np.asarray(outline, dtype=np.float64)] + [np.asarray(h, dtype=np.float64) for h in holes]
    if signed_area(loops[0]) <= 0:
        raise ValueError("triangulate: the outline must be counter-clockwise")
    points = np.concatenate(loops)
    starts = np.cumsum([0] + [len(loop) for loop in loops])
    ring = list(range(len(loops[0])))
    hole_rings = []
    for k, hole in enumerate(loops[1:], start=1):
        idx = list(range(starts[k], starts[k + 1]))
        hole_rings.append(idx if signed_area(hole) < 0 else idx[::-1])
    for hole in sorted(hole_rings, key=lambda h: -points[h, 0].max()):
        ring = _bridge(points, ring, hole)
    return _ear_clip(points, ring)


def _cross(o, a, b) -> float:
    return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])


def _in_triangle(p, a, b, c) -> bool:
    """Inside or on the border of the counter-clockwise triangle abc."""
    return _cross(a, b, p) >= -_EPS and _cross(b, c, p) >= -_EPS and _cross(c, a, p) >= -_EPS


def _bridge(points: np.ndarray, ring: list, hole: list) -> list:
    """Splice a clockwise hole into the ring through a visible pair of corners (Eberly's method)."""
    m_at = max(range(len(hole)), key=lambda i: points[hole[i], 0])
    m = points[hole[m_at]]
    best_x, edge_at = np.inf, None
    for i in range(len(ring)):
        a, b = points[ring[i]], points[ring[(i + 1) % len(ring)]]
        if not a[1] <= m[1] <= b[1] or a[1] == b[1]:  # only upward edges face a ray from inside
            continue
        x = a[0] + (m[1] - a[1]) * (b[0] - a[0]) / (b[1] - a[1])
        if m[0] <= x < best_x:
            best_x, edge_at = x, i
    if edge_at is None:
        raise ValueError("triangulate: a hole is not inside the outline")
    hit = np.array([best_x, m[1]])
    a_at, b_at = edge_at, (edge_at + 1) % len(ring)
    near = [i for i in (a_at, b_at) if np.linalg.norm(points[ring[i]] - hit) < 1e-9]
    p_at = near[0] if near else _visible_corner(points, ring, m, hit, a_at, b_at)
    copies = [i for i, v in enumerate(ring) if v == ring[p_at]]  # a corner on an earlier bridge is there twice
    p_at = next((i for i in copies if _sees(points, ring, i, m)), p_at)
    spliced = hole[m_at:] + hole[: m_at + 1]
    return ring[: p_at + 1] + spliced + ring[p_at:]


def _sees(points: np.ndarray, ring: list, i: int, target) -> bool:
    """Whether ``target`` lies in the interior angle of the ring at position ``i``."""
    q, nxt, prev = points[ring[i]], points[ring[(i + 1) % len(ring)]], points[ring[i - 1]]
    if _cross(q, nxt, prev) > 0:  # convex corner: between the outgoing and the incoming edge
        return _cross(q, nxt, target) >= 0 and _cross(q, target, prev) >= 0
    return not (_cross(q, prev, target) > 0 and _cross(q, target, nxt) > 0)


def _visible_corner(points: np.ndarray, ring: list, m, hit, a_at: int, b_at: int) -> int:
    """The ring corner that ``m`` can see, given the ray m -> hit crossing edge a-b inside it."""
    p_at = a_at if points[ring[a_at], 0] > points[ring[b_at], 0] else b_at
    p = points[ring[p_at]]
    # A reflex corner inside the triangle (m, hit, p) would block the view; take the one closest in angle.
    tri = (m, hit, p) if _cross(m, hit, p) > 0 else (m, p, hit)
    best, best_angle = p_at, np.inf
    for i in range(len(ring)):
        q = points[ring[i]]
        prev, nxt = points[ring[i - 1]], points[ring[(i + 1) % len(ring)]]
        if i == p_at or _cross(prev, q, nxt) >= 0 or not _in_triangle(q, *tri):
            continue
        angle = abs(np.arctan2(q[1] - m[1], q[0] - m[0]))
        if angle < best_angle:
            best, best_angle = i, angle
    return best


def _ear_clip(points: np.ndarray, ring: list) -> np.ndarray:
    """Cut off convex corners with no other corner in their triangle until one triangle is left."""
    ring = list(ring)
    triangles = []
    while len(ring) > 3:
        for i in range(len(ring)):
            ia, ib, ic = ring[i - 1], ring[i], ring[(i + 1) % len(ring)]
            a, b, c = points[ia], points[ib], points[ic]
            if _cross(a, b, c) <= _EPS:
                continue
            corners = {ia, ib, ic}
            if any(j not in corners and _in_triangle(points[j], a, b, c) for j in ring):
                continue
            triangles.append((ia, ib, ic))
            del ring[i]
            break
        else:
            raise ValueError("triangulate: no ear found (self-intersecting outline?)")
    triangles.append(tuple(ring))
    return np.array(triangles, dtype=np.int64)
