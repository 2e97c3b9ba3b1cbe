"""Inspection-pose selection: which candidate camera pose shows every pin against background, and measures it well.

The device measures a pin's centre line from its two edges, so a pin is only
inspectable where it is seen and nothing but background lies behind it.  For
every candidate pose of the cell the part turns through the in-hand range
about the closing axis (default -20..20 deg, as in the paper) and slides to the
corners of the cell's in-hand range (dx, dy at the extreme turns of its dtheta:
a part slid towards the palm can put a lead behind a finger, which no turn
shows).  Each pin's lateral surface is tested with area-weighted sample points
against two single-sample renders of each state: the whole scene (who wins the
pixel: the pin itself, the body, the fingers or another pin, by face id and
depth) and the scene without pins (is there body or finger behind the pin?).  A
pin's visibility is the share of its front-facing samples that are seen against
background at its worst turn, or at its worst slip corner where that covers
more than a quarter of it; a pose's score is its worst pin.

The device decides per frame which pins it can see (``service.vision.pins.occlusion``), so a pin a
finger covers at one corner of the range is still inspected in every other frame.  For a pose
that does not show every pin whole everywhere, the selection measures each pin's coverage: the
share of a grid of in-hand states over the cell's range (``COVERAGE_STEPS``, bin centres, so each
stands for an equal share of uniformly drawn frames) in which the pin is seen well enough to be
measured (``SLIP_VISIBLE``).  A pin seen in less than ``MOSTLY_SEEN`` of the range makes the build
refuse the pose; only a pin no state shows may be left uninspected (``--allow-occluded``).

The best pose wins; poses that show every pin fully tie, and among them the
pin models' predicted guard band (``pin_quality``: the bundle's own, computed
only for the poses that can still win, in the order below) rules out a pose
that would leave a pin less than half its allowed deviation; then the larger
pin image (projected pin length, the lever arm of the tip measurement), then
the cell's order.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from service.core import transforms as T
from service.core.atomic_file import atomic_write
from service.core.camera_model import CameraModel
from service.core.errors import UserError
from setup_tools.build.pin_models import pins_with_limits
from setup_tools.build.pin_quality import POOR_ACCEPT_SHARE, PoseQuality, predict_quality
from setup_tools.build.view_pairs import pair_quality, rank_pairs
from setup_tools.cad.mesh import BODY, PartMesh
from setup_tools.cell.description import Cell, InspectionPose
from setup_tools.cell.grasp import Grasp
from setup_tools.sim.render import Renderer, RenderItem
from setup_tools.sim.scene import CellScene, InHandState, range_corners

TURN_RANGE_DEG = 20.0  # the paper's in-hand turn range for the visibility check
ANGLE_STEP_DEG = 5.0  # turn angles tested at most this far apart, ends included (9 over +-20)
MEASURED_FROM = 0.3  # share of the pin length from the base left out: the pin check measures at 35..95 % and extrapolates
FULLY_VISIBLE = 0.97  # a pin this visible counts as whole: perspective at the body edge and pixel rounding cost ~1 %
# at a slip corner a pin may lose this much of its stretch to a finger: the device then still fits over half of its
# stations, out to the tip (header_1x4 front loses 18 % of an end lead at dx +2.5, dy +2.5 mm, -10 deg and measures)
SLIP_VISIBLE = 0.75
SAMPLES_PER_PIN = 4000  # ~1 per pixel of a 25 mm lead; the shares come out to ~1 %
DEPTH_TOL_MM = 0.2  # a surface nearer than the sample by more than this hides it
RENDER_SCALE = 0.5  # visibility renders at half resolution: 2x faster, the same verdicts on the sample parts
FINGER_REACH_MARGIN_MM = 5.0
TIE_VISIBILITY = 0.005
TIE_PIN_IMAGE = 0.05  # pin images within 5 % count as equal: the cell's order decides
MOSTLY_SEEN = 0.5  # a pin seen in less of the in-hand range than this: the build refuses the pose
COVERAGE_STEPS = (3, 3, 5)  # coverage grid: in-hand states per axis (dx, dy, dtheta), at the centres of equal bins

# classes of a pin sample, as in the report
CAUSES = ("occluded_body", "occluded_fingers", "occluded_pins", "in_front_of_body", "in_front_of_fingers", "in_front_of_pins",
          "out_of_image")
_FINGER_CODE = -3
_BACKGROUND_CODE = -1


@dataclass(frozen=True)
class PinVisibility:
    """One pin in one pose, at the in-hand state that decides it (``state``: dx mm, dy mm, dtheta deg):
    the share of its front-facing surface seen against background, and where the rest went (shares
    of the same surface, ``CAUSES``); ``slip_visible`` / ``slip_state``: its worst slip corner;
    ``seen``: its coverage, the share of the in-hand range where it is seen (None: not measured)."""

    index: int
    visible: float
    state: tuple
    causes: dict
    slip_visible: float = 1.0
    slip_state: tuple = (0.0, 0.0, 0.0)
    seen: float | None = None

    def to_dict(self) -> dict:
        return {"index": self.index, "visible": round(self.visible, 4), "worst_at": _state_dict(self.state),
                "slip_visible": round(self.slip_visible, 4), "slip_at": _state_dict(self.slip_state),
                "seen": None if self.seen is None else round(self.seen, 4),
                **{k: round(v, 4) for k, v in self.causes.items()}}


def _state_dict(state: tuple) -> dict:
    return {"dx_mm": round(state[0], 3), "dy_mm": round(state[1], 3), "dtheta_deg": round(state[2], 2)}


def state_text(state: tuple) -> str:
    """'+20 deg', or 'dx +2.5 mm, dy +2.5 mm, -10 deg' for a slipped state."""
    turn = f"{state[2]:+.0f} deg"
    return turn if state[0] == state[1] == 0 else f"dx {state[0]:+.1f} mm, dy {state[1]:+.1f} mm, {turn}"


@dataclass(frozen=True)
class PoseCandidate:
    """One candidate pose: ``status`` 'ok' (every pin fully visible), 'occluded' or 'out_of_image'."""

    name: str
    status: str
    pins: tuple = ()
    pin_image_px: float = 0.0
    reason: str = ""
    complete: bool = True  # False: the scan stopped once the pose could no longer win (its score is an upper bound)
    quality: PoseQuality | None = None  # None: not predicted (the pose could not win on visibility, or lost before)
    tile: np.ndarray | None = field(default=None, repr=False, compare=False)  # BGR preview, uint8

    @property
    def worst(self) -> PinVisibility | None:
        return min(self.pins, key=lambda p: p.visible) if self.pins else None

    @property
    def score(self) -> float:
        """Worst pin visibility (0..1); -1 when the part leaves the image."""
        return -1.0 if self.status == "out_of_image" else self.worst.visible

    def to_dict(self) -> dict:
        w = self.worst
        return {"name": self.name, "status": self.status, "score": round(self.score, 4),
                "worst_pin": None if w is None else w.index, "worst_at": None if w is None else _state_dict(w.state),
                "pin_image_px": round(self.pin_image_px, 1), "reason": self.reason, "complete": self.complete,
                "guard_band_mm": None if self.quality is None or self.quality.guard_band_mm is None
                else round(self.quality.guard_band_mm, 4),
                "quality": None if self.quality is None else self.quality.to_dict(),
                "pins": [p.to_dict() for p in self.pins]}

    def models_input(self, pins: list[dict]) -> list[dict]:
        """``pins`` (``pins_with_limits``) with this pose's ``inspect`` flag (some in-hand state shows the pin:
        the device checks it in every frame that does) and visibility: what the pin models are built from,
        for the prediction and for the bundle alike."""
        by_index = {p.index: p for p in self.pins}
        return [{**p, "inspect": _seen(by_index[p["index"]]) > 0, "visibility": round(by_index[p["index"]].visible, 4)}
                for p in pins]


@dataclass(frozen=True)
class PoseSelection:
    """Every candidate's visibility and the chosen pose (None when the part leaves the image in all)."""

    candidates: tuple
    chosen: str | None
    angles_deg: np.ndarray
    forced: bool = False
    slip_corners: tuple = ()  # (dx mm, dy mm, dtheta deg) tested besides the turns
    pairs: tuple = ()  # two views: every ranked ``view_pairs.ViewPair``, the chosen one first among the predicted
    views: tuple = ()  # the chosen views' names, the first being ``chosen`` (two views: the chosen pair)

    @property
    def chosen_candidate(self) -> PoseCandidate | None:
        return next((c for c in self.candidates if c.name == self.chosen), None)

    @property
    def chosen_pair(self):
        return next((p for p in self.pairs if p.names == self.views), None)

    def _chosen_pins(self, below: float) -> list[int]:
        names = self.views or (self.chosen,)
        return sorted({p.index for c in self.candidates if c.name in names for p in c.pins if _seen(p) < below})

    def occluded_pins(self) -> list[int]:
        """Pins of the chosen pose(s) seen in less than ``MOSTLY_SEEN`` of the in-hand range: the build refuses."""
        return self._chosen_pins(MOSTLY_SEEN)

    def unseen_pins(self) -> list[int]:
        """Pins of the chosen pose(s) that no in-hand state shows: ``--allow-occluded`` leaves them uninspected."""
        return self._chosen_pins(1e-9)

    def partly_hidden(self) -> list[PinVisibility]:
        """The chosen pose(s)' pins that some in-hand states hide (the device rejects those frames), worst first."""
        names = self.views or (self.chosen,)
        return sorted((p for c in self.candidates if c.name in names for p in c.pins if 0 < _seen(p) < 1),
                      key=_seen)

    def problem(self) -> str | None:
        """One line on the pins the chosen pose(s) hide over most of the in-hand range, or None when none."""
        for name in self.views[1:]:
            c = next(c for c in self.candidates if c.name == name)
            hidden = [p for p in c.pins if _seen(p) < MOSTLY_SEEN]
            if hidden:
                w = min(hidden, key=_seen)
                return (f"view '{c.name}' of the pair {' + '.join(self.views)} hides pin {w.index} over most of the "
                        f"in-hand range: {_coverage_text(w)}")
        c = self.chosen_candidate
        if c is None:
            first = self.candidates[0].reason if self.candidates else "no candidate poses"
            return first if self.forced else f"the part leaves the image in every candidate pose (first: {first})"
        hidden = self.occluded_pins()
        if not hidden:
            return None
        w = min((p for p in c.pins if p.index in hidden), key=_seen)
        pins, many = ", ".join(map(str, hidden)), len(hidden) > 1
        if self.forced or len(self.candidates) == 1:
            return f"pose '{c.name}' hides pin{'s' if many else ''} {pins} over most of the in-hand range: {_coverage_text(w)}"
        return (f"every candidate pose occludes a pin; best: pose {c.name}, where pin{'s' if many else ''} "
                f"{pins} {'are' if many else 'is'} hidden over most of the in-hand range: {_coverage_text(w)}")

    def poor_pins(self) -> list:
        """The chosen pose's inspected pins whose predicted accept limit is under half their allowed deviation
        (two views: all pins when the pair's circle rule leaves that little)."""
        pair = self.chosen_pair
        if pair is not None:
            c = self.chosen_candidate
            return list(c.quality.pins) if pair.poor and c is not None and c.quality is not None else []
        c = self.chosen_candidate
        return [] if c is None or c.quality is None else c.quality.poor_pins

    def quality_problem(self) -> str | None:
        """One line on the chosen pose's poor pins (the worst named, with its numbers and what to change),
        or None when every inspected pin keeps at least half its allowed deviation."""
        pair = self.chosen_pair
        if pair is not None:
            if not pair.poor:
                return None
            guard = "no guard band" if pair.vector_guard_band_mm is None else f"guard band {pair.vector_guard_band_mm:.3f} mm"
            return (f"views {' + '.join(pair.names)}: the circle rule's {guard} leaves "
                    f"{100 * (pair.accept_share if pair.accept_share is not None else 0):.0f} % of the allowed deviation, "
                    f"under {100 * POOR_ACCEPT_SHARE:.0f} %; change: a cell with other poses or a larger hole (--hole-diameter)")
        c = self.chosen_candidate
        if c is None or c.quality is None or not c.quality.poor:
            return None
        q = c.quality
        if not q.pins:
            return f"pose '{c.name}': {q.problem}"
        poor = [p.index for p in q.poor_pins]
        others = [o for o in self.candidates if o.quality is not None and o.name != c.name]
        if self.forced:
            change = "another pose (leave out --pose to compare the cell's)"
        elif others:
            change = f"a cell with other poses ({', '.join(o.name for o in others)} measure no better)"
        else:
            change = "a cell with other poses"
        return (f"pose '{c.name}' would measure pin{'s' if len(poor) > 1 else ''} {', '.join(map(str, poor))} poorly: "
                f"{q.worst.text()}, under {100 * POOR_ACCEPT_SHARE:.0f} % of it; change: {change} "
                f"or a larger hole (--hole-diameter)")

    def to_dict(self) -> dict:
        return {"chosen": self.chosen, "views": list(self.views or (self.chosen,)),
                "pairs": [p.to_dict() for p in self.pairs], "forced": self.forced, "fully_visible": FULLY_VISIBLE,
                "slip_visible": SLIP_VISIBLE, "turn_angles_deg": [round(float(a), 3) for a in self.angles_deg],
                "slip_corners": [_state_dict(s) for s in self.slip_corners],
                "candidates": [c.to_dict() for c in self.candidates]}

    def table(self) -> str:
        """The candidates as text, the chosen one starred."""
        lo, hi = self.angles_deg[0], self.angles_deg[-1]
        slip = f", sliding to {state_text(self.slip_corners[-1]).replace('+', '+-')}" if self.slip_corners else ""
        lines = [f"inspection poses (worst pin seen against background, turning {lo:+.0f}..{hi:+.0f} deg{slip}; "
                 "guard band predicted by the pin models):",
                 f"  {'pose':<12} {'status':<13} {'worst':>8}  {'pin':>3} {'at':<31} {'pin px':>7} {'guard mm':>9}  lost to"]
        for c in self.candidates:
            mark = "*" if c.name in (self.views or (self.chosen,)) else " "
            if c.status == "out_of_image":
                lines.append(f"{mark} {c.name:<12} {'out of image':<13} {'-':>8}  {'-':>3} {'-':<31} {'-':>7} {'-':>9}  "
                             f"{c.reason}")
                continue
            w = c.worst
            lost = _main_cause(w) if w.visible < 1.0 else "-"
            covered = [p for p in c.pins if p.seen is not None and p.seen < 1]
            if covered:
                least = min(covered, key=_seen)
                lost += f"; pin {least.index} seen in {100 * least.seen:.0f} % of the in-hand range"
            worst = ("" if c.complete else "<= ") + f"{100 * w.visible:.1f}%"
            lines.append(f"{mark} {c.name:<12} {c.status:<13} {worst:>8}  {w.index:>3} {state_text(w.state):<31} "
                         f"{c.pin_image_px:7.0f} {_guard_text(c.quality):>9}  {lost}")
        if not all(c.complete for c in self.candidates):
            lines.append("  <=: scan stopped at the first state where the pose could no longer win")
        lines.append(f"  guard mm: POOR leaves a pin less than {100 * POOR_ACCEPT_SHARE:.0f} % of its allowed deviation; "
                     "-: not predicted (the pose could not win)")
        if self.pairs:
            lines.append("view pairs (worst pin visibility in either view; worst pin's angle between its two measuring "
                         "directions, 90 covers every bend; circle rule's guard band):")
            lines.append(f"  {'views':<24} {'worst':>7} {'sep deg':>8} {'pin px':>7} {'guard mm':>9} {'accept':>7}")
            for p in self.pairs:
                mark = "*" if p.names == self.views else " "
                guard = "-" if p.vector_guard_band_mm is None else f"{p.vector_guard_band_mm:.3f}"
                share = "-" if p.accept_share is None else f"{100 * p.accept_share:.0f}%"
                lines.append(f"{mark} {' + '.join(p.names):<24} {100 * p.visible:6.1f}% {p.separation_deg:8.1f} "
                             f"{p.pin_image_px:7.0f} {guard:>9} {share:>7}")
        return "\n".join(lines)


def _guard_text(q: PoseQuality | None) -> str:
    if q is None:
        return "-"
    if q.guard_band_mm is None:
        return "unmeasured"
    return f"{q.guard_band_mm:.3f}" + (" POOR" if q.poor else "")


def _seen(p: PinVisibility) -> float:
    """The pin's coverage; a pin whose coverage was not measured counts as seen where it is fully visible."""
    return p.seen if p.seen is not None else float(p.visible >= FULLY_VISIBLE)


def _coverage_text(p: PinVisibility) -> str:
    return (f"pin {p.index} seen in {100 * _seen(p):.0f} % of it, under {100 * MOSTLY_SEEN:.0f} % "
            f"(worst {100 * p.visible:.0f} % visible at {state_text(p.state)}, {_main_cause(p)})")


def _main_cause(p: PinVisibility) -> str:
    k, v = max(p.causes.items(), key=lambda kv: kv[1])
    return f"{k.replace('_', ' ')} {100 * v:.0f} %"


@dataclass(frozen=True)
class _PinSamples:
    """Area-weighted points on the pins' lateral surfaces, object frame: (S, 3) points and normals, (S,) pin."""

    points: np.ndarray
    normals: np.ndarray
    pin: np.ndarray
    indices: tuple


def pin_samples(part: PartMesh, *, per_pin: int = SAMPLES_PER_PIN, seed: int = 0) -> _PinSamples:
    """``per_pin`` points per pin on its faces along its axis, from ``MEASURED_FROM`` of its length to
    the tip (the surface the centre-line measurement sees; end caps and the junction with the body,
    which perspective always tucks behind the body's front edge, left out)."""
    rng = np.random.default_rng(seed)
    normals = part.face_normals()
    v = part.vertices_mm[part.faces]
    area = 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)
    draw = int(np.ceil(per_pin / (1.0 - MEASURED_FROM) * 1.3))
    pts, nrm, idx = [], [], []
    for p in part.pins:
        faces = np.flatnonzero((part.face_labels == p.index) & (np.abs(normals @ p.axis) < 0.7) & (area > 0))
        if len(faces) == 0:
            continue
        f = rng.choice(faces, size=draw, p=area[faces] / area[faces].sum())
        a, b = rng.random((2, draw))
        flip = a + b > 1
        a, b = np.where(flip, 1 - a, a), np.where(flip, 1 - b, b)
        tri = v[f]
        x = tri[:, 0] + a[:, None] * (tri[:, 1] - tri[:, 0]) + b[:, None] * (tri[:, 2] - tri[:, 0])
        along = (x - p.base_mm) @ p.axis
        keep = np.flatnonzero((along >= MEASURED_FROM * p.length_mm) & (along <= p.length_mm))[:per_pin]
        pts.append(x[keep])
        nrm.append(normals[f[keep]])
        idx.append(np.full(len(keep), p.index))
    if not sum(len(i) for i in idx):
        raise UserError(f"{part.name}: the pins have no surface along their axes to test for visibility")
    return _PinSamples(np.concatenate(pts), np.concatenate(nrm), np.concatenate(idx), tuple(p.index for p in part.pins))


def _winner_codes(part: PartMesh, fingers: PartMesh) -> np.ndarray:
    """Per face of a [part, fingers] render: BODY (0), pin k or the finger code, and the background
    code last (face id -1 indexes it)."""
    labels = np.where(part.face_labels >= 1, part.face_labels, BODY)
    return np.concatenate([labels, np.full(len(fingers.faces), _FINGER_CODE), [_BACKGROUND_CODE]]).astype(np.int32)


def _classify(samples: _PinSamples, cam_T_obj: np.ndarray, camera, scene, bare, codes: np.ndarray,
              body_faces: int) -> dict:
    """Per pin: share of its front-facing samples seen against background, and per cause.  ``bare``: the
    render of [body, fingers] (its first ``body_faces`` face ids are the body's)."""
    p = T.apply(cam_T_obj, samples.points)
    n = T.rotate_vectors(cam_T_obj, samples.normals)
    front = np.einsum("ij,ij->i", n, p) < 0
    p, pin = p[front], samples.pin[front]
    ahead = p[:, 2] > 1.0
    uv = np.round(camera.project(np.where(ahead[:, None], p, (0.0, 0.0, 1.0)))).astype(np.int64)
    h, w = scene.depth_mm.shape
    inside = (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] < w) & (uv[:, 1] < h) & ahead
    iu, iv = np.where(inside, uv[:, 0], 0), np.where(inside, uv[:, 1], 0)
    winner = codes[scene.face_id[iv, iu]]
    nearer = (winner != _BACKGROUND_CODE) & (winner != pin) & (scene.depth_mm[iv, iu] < p[:, 2] - DEPTH_TOL_MM) & inside
    behind = (bare.depth_mm[iv, iu] > 0) & inside
    # a pin in front of another: pixels where a sample of another pin is hidden by this one
    lin = iv * w + iu
    hidden_by_pin = nearer & (winner >= 1)
    over = np.isin(pin * (h * w) + lin, winner[hidden_by_pin].astype(np.int64) * (h * w) + lin[hidden_by_pin])
    cause = {
        "occluded_body": nearer & (winner == BODY),
        "occluded_fingers": nearer & (winner == _FINGER_CODE),
        "occluded_pins": hidden_by_pin,
        "in_front_of_body": inside & ~nearer & behind & (bare.face_id[iv, iu] < body_faces),
        "in_front_of_fingers": inside & ~nearer & behind & (bare.face_id[iv, iu] >= body_faces),
        "in_front_of_pins": inside & ~nearer & ~behind & over,
        "out_of_image": ~inside,
    }
    good = inside & ~nearer & ~behind & ~over
    out = {}
    for k in samples.indices:
        mine = pin == k
        total = max(int(mine.sum()), 1)
        out[k] = (float(good[mine].sum()) / total, {c: float(m[mine].sum()) / total for c, m in cause.items()})
    return out


def _pin_image_px(part: PartMesh, camera, cam_T_obj: np.ndarray) -> float:
    """Mean projected pin length, px."""
    base = camera.project(T.apply(cam_T_obj, np.array([p.base_mm for p in part.pins])))
    tip = camera.project(T.apply(cam_T_obj, np.array([p.tip_mm for p in part.pins])))
    return float(np.mean(np.linalg.norm(tip - base, axis=1)))


def _scan_states(angles_deg: np.ndarray, slip_corners: tuple) -> list[tuple[tuple, bool]]:
    """(state, is a slip corner) in scan order: the extreme turns, the slip corners, the other turns
    (the worst cases first, so that a losing pose stops early)."""
    turns = [((0.0, 0.0, float(a)), False) for a in sorted(angles_deg, key=lambda a: -abs(a))]
    return turns[:2] + [(c, True) for c in slip_corners] + turns[2:]


def slip_corners(in_hand_range) -> tuple:
    """The corners (dx mm, dy mm, dtheta deg) of the in-hand range, at its extreme turns; none without slip."""
    r = in_hand_range
    if r.dx_mm == 0 and r.dy_mm == 0:
        return ()
    turns = (-r.dtheta_deg, r.dtheta_deg) if r.dtheta_deg else (0.0,)
    return tuple(dict.fromkeys((float(sx * r.dx_mm), float(sy * r.dy_mm), float(t))
                               for sx in (-1, 1) for sy in (-1, 1) for t in turns))


def _decisive(turned: dict, slipped: dict) -> dict:
    """Per pin the (share, state, causes) that decides it: its worst turn, or its worst slip corner
    where that covers more than ``SLIP_VISIBLE`` allows and more than the turns do."""
    out = dict(turned)
    for k, s in slipped.items():
        if s[0] < SLIP_VISIBLE and (k not in out or s[0] < out[k][0]):
            out[k] = s
    return out


def _evaluate_pose(part: PartMesh, cell: Cell, grasp: Grasp, pose: InspectionPose, angles_deg: np.ndarray,
                  corners: tuple, renderer: Renderer, samples: _PinSamples, *, bare_part: PartMesh | None,
                  stop_below: float) -> PoseCandidate:
    """Visibility of every pin in ``pose`` over ``angles_deg`` (turn about the closing axis, degrees) and
    the slip ``corners``; the scan stops once a pin's visibility drops below ``stop_below``."""
    scene = CellScene(cell, part, grasp, pose)
    r = cell.in_hand_range
    preview = _nominal_preview(renderer, scene, part, cell)
    try:
        scene.check_in_image(range_corners(r.dx_mm, r.dy_mm, r.dtheta_deg))
    except UserError as e:
        return PoseCandidate(pose.name, "out_of_image", reason=str(e).split(": ", 1)[-1], tile=preview[0])
    worst: dict[bool, dict[int, tuple]] = {False: {}, True: {}}  # per pin (share, state, causes), turns / slip corners
    complete = True
    for state, slip in _scan_states(angles_deg, corners):
        decisive = _decisive(*worst.values())
        if decisive and min(w[0] for w in decisive.values()) < stop_below:
            complete = False
            break
        for k, (share, causes) in _state_visibility(scene, bare_part, state, renderer, samples).items():
            if k not in worst[slip] or share < worst[slip][k][0]:
                worst[slip][k] = (share, state, causes)
    decisive = _decisive(*worst.values())
    no_slip = (1.0, (0.0, 0.0, 0.0))
    pins = tuple(PinVisibility(k, *decisive[k], *worst[True].get(k, no_slip)[:2]) for k in samples.indices)
    status = "ok" if min(p.visible for p in pins) >= FULLY_VISIBLE else "occluded"
    if status == "ok":  # whole at every turn and slip corner: seen everywhere
        pins = tuple(replace(p, seen=1.0) for p in pins)
    image_px = _pin_image_px(part, cell.camera, pose.cam_T_g @ grasp.g_T_obj)
    return PoseCandidate(pose.name, status, pins, image_px, tile=_colour_pins(*preview, pins), complete=complete)


def _state_visibility(scene: CellScene, bare_part: PartMesh | None, state: tuple, renderer: Renderer,
                      samples: _PinSamples) -> dict:
    """``_classify`` of the part at in-hand ``state`` (dx mm, dy mm, dtheta deg) in ``scene``'s pose."""
    part, pose = scene.part, scene.pose
    g_T_obj = InHandState(*state).g_T_obj(scene.grasp)
    full = renderer.render(scene.items(part, g_T_obj), lighting=scene.cell.lighting, gray=False)  # ids and depth decide
    bare_items = [RenderItem(scene.fingers, pose.cam_T_g)]
    if bare_part is not None:
        bare_items.insert(0, RenderItem(bare_part, pose.cam_T_g @ g_T_obj))
    bare = renderer.render(bare_items, lighting=scene.cell.lighting, gray=False)
    return _classify(samples, pose.cam_T_g @ g_T_obj, renderer.camera, full, bare, _winner_codes(part, scene.fingers),
                     0 if bare_part is None else len(bare_part.faces))


def coverage_states(in_hand_range) -> tuple:
    """The coverage grid (dx mm, dy mm, dtheta deg): ``COVERAGE_STEPS`` bin centres per axis of the range."""
    r = in_hand_range
    axes = [[0.0] if half == 0 else [float(half * ((2 * i + 1) / n - 1)) for i in range(n)]
            for half, n in zip((r.dx_mm, r.dy_mm, r.dtheta_deg), COVERAGE_STEPS)]
    return tuple(itertools.product(*axes))


def _with_coverage(c: PoseCandidate, part: PartMesh, cell: Cell, grasp: Grasp, renderer: Renderer,
                   samples: _PinSamples, bare_part: PartMesh | None) -> PoseCandidate:
    """``c`` with every pin's coverage: the share of ``coverage_states`` where at least ``SLIP_VISIBLE``
    of it is seen against background (what the device needs to measure it in that frame)."""
    scene = CellScene(cell, part, grasp, cell.pose(c.name))
    states = coverage_states(cell.in_hand_range)
    seen = dict.fromkeys(samples.indices, 0)
    for state in states:
        for k, (share, _) in _state_visibility(scene, bare_part, state, renderer, samples).items():
            seen[k] += share >= SLIP_VISIBLE
    return replace(c, pins=tuple(replace(p, seen=seen[p.index] / len(states)) for p in c.pins))


def _nominal_preview(renderer: Renderer, scene: CellScene, part: PartMesh, cell: Cell, *, margin_px: int = 12):
    """(grey BGR crop, pin label crop) of the part at the nominal grasp in this pose, for the preview sheet."""
    cam_T_obj = scene.pose.cam_T_g @ scene.grasp.g_T_obj
    res = renderer.render(scene.items(part, scene.grasp.g_T_obj), lighting=cell.lighting)
    h, w = res.gray.shape
    p = T.apply(cam_T_obj, part.vertices_mm)
    uv = renderer.camera.project(p[p[:, 2] > 1.0]) if np.any(p[:, 2] > 1.0) else np.zeros((1, 2))
    u0, v0 = np.clip(np.floor(uv.min(axis=0)).astype(int) - margin_px, 0, (w - 1, h - 1))
    u1, v1 = np.clip(np.ceil(uv.max(axis=0)).astype(int) + margin_px + 1, (u0 + 1, v0 + 1), (w, h))
    crop = np.s_[v0:v1, u0:u1]
    grey = np.clip(res.gray[crop] * 255.0, 0, 255).astype(np.uint8)
    return cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR), res.label_image(0, part.face_labels)[crop]


def _visibility_colour(share: float) -> tuple[int, int, int]:
    """BGR: green fully visible, amber partly, red mostly lost."""
    if share >= FULLY_VISIBLE:
        return (60, 200, 60)
    return (0, 170, 255) if share >= 0.5 else (40, 40, 230)


def _colour_pins(tile: np.ndarray, labels: np.ndarray, pins: tuple) -> np.ndarray:
    out = tile.copy()
    for p in pins:
        m = labels == p.index
        out[m] = (0.35 * out[m] + 0.65 * np.array(_visibility_colour(p.visible))).astype(np.uint8)
    return out


def select_pose(part: PartMesh, cell: Cell, grasp: Grasp, *, pose_name: str | None = None,
                turn_range_deg: float | None = None, pins: list[dict] | None = None, views: int = 1) -> PoseSelection:
    """Evaluate the cell's candidate poses (or only ``pose_name``; with two views a comma-separated pair)
    and choose one, or with ``views`` 2 the pair of ``view_pairs.rank_pairs``.

    ``turn_range_deg``: +- turn about the closing axis (default: 20 deg or the cell's range if wider).
    ``pins``: ``pins_with_limits`` (default: holes of pin + 0.4 mm), the allowed deviations the
    predicted guard band is held against.  The part leaving the image is a candidate's status,
    never an exception.  Its renderers live only here, one after the other: a renderer that has
    drawn before another one's context is released draws garbage afterwards (Mesa EGL), so a
    caller's renderer must not draw before this returns.
    """
    if not part.pins:
        raise UserError(f"{part.name}: no pins found; a bundle without pins would accept every part")
    turn = max(TURN_RANGE_DEG, cell.in_hand_range.dtheta_deg) if turn_range_deg is None else float(turn_range_deg)
    if turn < 0:
        raise UserError(f"turn range must be >= 0 deg, got {turn}")
    angles_deg = np.linspace(-turn, turn, int(np.ceil(2 * turn / ANGLE_STEP_DEG)) + 1)
    if views not in (1, 2):
        raise UserError(f"--views must be 1 or 2, got {views}")
    forced = None if pose_name is None else tuple(n.strip() for n in pose_name.split(","))
    if forced is not None and len(forced) != views:
        raise UserError(f"--pose: {views} view(s) asked for, {len(forced)} pose(s) named ('{pose_name}')")
    poses = [cell.pose(n) for n in forced] if forced is not None else list(cell.inspection_poses)
    if views == 2 and len(poses) < 2:
        raise UserError(f"{cell.source}: inspection_poses: two views need at least two candidate poses, the cell has {len(poses)}")
    corners = slip_corners(cell.in_hand_range)
    short = _short_fingers(cell, part, grasp)
    samples = pin_samples(part)
    body = part.face_labels < 1
    bare_part = part.submesh(body) if body.any() else None
    candidates = []
    with Renderer(_scaled_camera(cell.camera, RENDER_SCALE), samples=0, jitter=1) as half:
        for p in poses:
            done = [min(c.score, FULLY_VISIBLE) for c in candidates if c.status != "out_of_image" and c.complete]
            stop_below = max(done) - TIE_VISIBILITY if done and views == 1 else -np.inf  # below it a pose can't win any more
            candidates.append(_evaluate_pose(part, short, grasp, p, angles_deg, corners, half, samples,
                                             bare_part=bare_part, stop_below=stop_below))
        # the coverage of the poses that may be chosen and hide a pin somewhere (the rest need none)
        may_win = range(len(candidates)) if views == 2 else _tie_order(candidates)
        for i in may_win:
            if candidates[i].status == "occluded" and candidates[i].complete:
                candidates[i] = _with_coverage(candidates[i], part, short, grasp, half, samples, bare_part)
    pins = pins_with_limits(part, None) if pins is None else pins
    with Renderer(cell.camera) as full:  # the pin models' own resolution and anti-aliasing
        if views == 2:
            candidates, pairs = _choose_pair(candidates, part, cell, grasp, pins, full)
            names = pairs[0].names if pairs else ()
            return PoseSelection(tuple(candidates), names[0] if names else None, angles_deg, forced=forced is not None,
                                 slip_corners=corners, pairs=tuple(pairs), views=names)
        candidates, chosen = _choose(candidates, part, cell, grasp, pins, full)
    return PoseSelection(tuple(candidates), chosen, angles_deg, forced=pose_name is not None, slip_corners=corners)


def _scaled_camera(camera: CameraModel, scale: float) -> CameraModel:
    """The same camera at ``scale`` times the resolution (pixel centres kept: u' = (u + 0.5) s - 0.5)."""
    if scale == 1.0:
        return camera
    K = camera.K.copy()
    K[:2, :2] *= scale
    K[:2, 2] = (K[:2, 2] + 0.5) * scale - 0.5
    return CameraModel(K=K, dist=camera.dist, width=max(1, round(camera.width * scale)),
                       height=max(1, round(camera.height * scale)))


def _short_fingers(cell: Cell, part: PartMesh, grasp: Grasp) -> Cell:
    """The cell with parametric fingers cut a little above the highest point the turning part reaches:
    from 150 mm away the rays to a pin cross the finger plane near the pin's own height, and the
    shorter fingers shrink every render's rectangle."""
    g = cell.gripper
    if g.finger_cad is not None:
        return cell
    v = T.apply(grasp.g_T_obj, part.vertices_mm)
    reach = float(np.max(np.hypot(v[:, 0], v[:, 1]))) + FINGER_REACH_MARGIN_MM + g.pad_height_mm / 2
    return replace(cell, gripper=replace(g, finger_length_mm=min(g.finger_length_mm, reach)))


def _tie_order(candidates) -> list[int]:
    """Indices of the candidates that tie on the best worst-pin visibility (every fully visible pose
    ties), in the order that wins among them: a pin image within 5 % of the largest in the cell's
    order, then the smaller images, larger first."""
    seen = [i for i, c in enumerate(candidates) if c.status != "out_of_image"]
    if not seen:
        return []
    capped = {i: min(candidates[i].score, FULLY_VISIBLE) for i in seen}
    best = max(capped.values())
    tied = [i for i in seen if capped[i] >= best - TIE_VISIBILITY]
    largest = max(candidates[i].pin_image_px for i in tied)
    near = [i for i in tied if candidates[i].pin_image_px >= largest * (1 - TIE_PIN_IMAGE)]
    return near + sorted((i for i in tied if i not in near), key=lambda i: -candidates[i].pin_image_px)


def _choose(candidates: list, part: PartMesh, cell: Cell, grasp: Grasp, pins: list[dict],
            renderer: Renderer) -> tuple[list, str | None]:
    """(candidates with their predicted quality, the chosen name): in ``_tie_order`` the first whose pin
    models leave every inspected pin at least half its allowed deviation; the later ones are not
    predicted.  When none does, the one that leaves the most (the build then refuses it)."""
    order = _tie_order(candidates)
    candidates = list(candidates)
    for i in order:
        c = candidates[i]
        inputs = c.models_input(pins)
        if not any(p["inspect"] for p in inputs):  # nothing to measure: the visibility check refuses it
            continue
        candidates[i] = replace(c, quality=predict_quality(part, cell, cell.pose(c.name), grasp, inputs, renderer))
        if not candidates[i].quality.poor:
            return candidates, c.name
    predicted = [i for i in order if candidates[i].quality is not None]
    if predicted:
        return candidates, candidates[max(predicted, key=lambda i: candidates[i].quality.accept_share)].name
    return candidates, candidates[order[0]].name if order else None


MAX_PAIRS_PREDICTED = 4  # pin models cost ~5 s a pose: the best-ranked pairs are predicted until one measures well


def _choose_pair(candidates: list, part: PartMesh, cell: Cell, grasp: Grasp, pins: list[dict],
                 renderer: Renderer) -> tuple[list, list]:
    """(candidates with the predicted quality of the poses tried, the ranked pairs with the chosen one first):
    in ``rank_pairs`` order the first pair whose circle rule leaves every pin at least half its allowed
    deviation, else the predicted pair that leaves the most (the build then refuses it)."""
    ranked = rank_pairs(candidates, part, cell, grasp, fully_visible=FULLY_VISIBLE)
    candidates = list(candidates)
    index = {c.name: i for i, c in enumerate(candidates)}
    qualities, predicted = {}, []
    for k, pair in enumerate(ranked[:MAX_PAIRS_PREDICTED]):
        for name in pair.names:
            if name not in qualities:
                c = candidates[index[name]]
                q = predict_quality(part, cell, cell.pose(name), grasp, c.models_input(pins), renderer)
                candidates[index[name]] = replace(c, quality=q)
                qualities[name] = q
        ranked[k] = pair_quality(pair, qualities, part, cell, grasp)
        predicted.append(k)
        if not ranked[k].poor:
            break
    if predicted:
        best = next((k for k in predicted if not ranked[k].poor), None)
        if best is None:
            best = max(predicted, key=lambda k: ranked[k].accept_share)
        ranked.insert(0, ranked.pop(best))
    return candidates, ranked


SHEET_CELL = (320, 400)  # (width, height) px of one pose's picture on the preview sheet
_CAPTION_PX = 80


def write_sheet(selection: PoseSelection, path: str | Path) -> Path:
    """The preview sheet (the paper's Fig. 6): every candidate at the nominal grasp, pins coloured by
    their worst visibility (green whole, amber partly, red mostly lost), name, score and predicted
    guard band; the chosen pose framed (two views: both, and the pair under them).  Written atomically as PNG."""
    tiles = [c.tile for c in selection.candidates]
    scale = min(2.0, *(min(SHEET_CELL[0] / t.shape[1], SHEET_CELL[1] / t.shape[0]) for t in tiles))
    cw, ch = SHEET_CELL
    columns = min(3, len(tiles))
    rows = -(-len(tiles) // columns)
    sheet = np.full((rows * (ch + _CAPTION_PX), columns * cw, 3), 24, np.uint8)
    for k, (c, tile) in enumerate(zip(selection.candidates, tiles)):
        r, col = divmod(k, columns)
        y0, x0 = r * (ch + _CAPTION_PX), col * cw
        small = cv2.resize(tile, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        small = small[:ch, :cw]
        oy, ox = y0 + _CAPTION_PX + (ch - small.shape[0]) // 2, x0 + (cw - small.shape[1]) // 2
        sheet[oy : oy + small.shape[0], ox : ox + small.shape[1]] = small
        if c.status == "out_of_image":
            score = "part leaves the image"
        else:
            w = c.worst
            score = (("" if c.complete else "<= ") + f"{100 * w.visible:.0f} %"
                     + ("" if c.status == "ok" else f" (pin {w.index}) at {state_text(w.state)}"))
        views = selection.views or (selection.chosen,)
        chosen = c.name in views
        colour = (60, 200, 60) if c.status == "ok" else (0, 170, 255) if c.status == "occluded" else (40, 40, 230)
        mark = "" if not chosen else "  CHOSEN" if len(views) == 1 else f"  VIEW {views.index(c.name) + 1}"
        cv2.putText(sheet, c.name + mark, (x0 + 8, y0 + 18), cv2.FONT_HERSHEY_SIMPLEX, 0.55,
                    (255, 255, 255), 1, cv2.LINE_AA)
        for line, text in enumerate(score.split(" at ", 1)):  # the state that hides the pin on a line of its own
            cv2.putText(sheet, ("at " if line else "") + text, (x0 + 8, y0 + 38 + 18 * line), cv2.FONT_HERSHEY_SIMPLEX,
                        0.5 if line == 0 else 0.45, colour, 1, cv2.LINE_AA)
        q = c.quality
        guard = "guard band not predicted" if q is None else f"guard band {_guard_text(q)}" + (
            "" if q.guard_band_mm is None else " mm")
        cv2.putText(sheet, guard, (x0 + 8, y0 + 74), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                    (200, 200, 200) if q is None else (40, 40, 230) if q.poor else (60, 200, 60), 1, cv2.LINE_AA)
        if chosen:
            cv2.rectangle(sheet, (x0 + 2, y0 + 2), (x0 + cw - 3, y0 + ch + _CAPTION_PX - 3), (60, 200, 60), 3)
    pair = selection.chosen_pair
    if pair is not None:  # the pair on a line of its own under the poses
        strip = np.full((_CAPTION_PX // 2, sheet.shape[1], 3), 24, np.uint8)
        guard = "" if pair.vector_guard_band_mm is None else f", circle guard band {pair.vector_guard_band_mm:.3f} mm"
        cv2.putText(strip, f"views {' + '.join(pair.names)}: directions {pair.separation_deg:.0f} deg apart{guard}",
                    (8, 26), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (40, 40, 230) if pair.poor else (60, 200, 60), 1, cv2.LINE_AA)
        sheet = np.concatenate([sheet, strip])
    return atomic_write(Path(path), png_bytes(sheet))


def png_bytes(image: np.ndarray) -> bytes:
    """PNG file contents of a uint8 image (the same pixels give the same bytes)."""
    ok, data = cv2.imencode(".png", image)
    if not ok:
        raise RuntimeError(f"PNG encoding failed for an image of shape {image.shape}")
    return data.tobytes()
