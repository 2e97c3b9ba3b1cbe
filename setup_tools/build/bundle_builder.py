"""CAD + grasp + cell -> part bundle: the set-up pipeline, stage by stage, timed.

Stages (``BUILD_STAGES``, the paper's Table II): load the CAD file, segment its
pins (both in the CLI, timed by the same clock), choose the inspection pose by
simulated pin visibility, templates for that pose over the constrained 3-DOF
grasp manifold, the projected finger mask, the pin models, then the bundle.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import os
import time
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from service import __version__
from service.bundle.archive import BundleError, generate_key_pair, read_bundle, write_bundle
from service.bundle.contract import COARSE_LEVEL, MAX_TEMPLATE_POINTS, SCHEMA_VERSION, SYMBOL_LIMITS, VIEW, view_array_name
from service.core import transforms as T
from service.core.atomic_file import atomic_write
from service.core.errors import UserError
from setup_tools.build.pin_models import body_outline, pins_with_limits
from setup_tools.build.pose_selection import MOSTLY_SEEN, PoseSelection, png_bytes, select_pose, write_sheet
from setup_tools.build.templates import angle_step_deg, build_templates
from setup_tools.cad.mesh import PartMesh
from setup_tools.cell.description import Cell, InspectionPose
from setup_tools.cell.grasp import Grasp, finger_mesh
from setup_tools.progress import progress
from setup_tools.sim.render import Renderer, RenderItem
from setup_tools.sim.scene import range_corners

FINGER_MARGIN_PX = 3
WINDOW_MARGIN_PX = 24
MIN_SCORE = 0.75  # Steger similarity of the visible model; other parts reached 0.62 on the LED model
DEFAULT_MAX_TILT_DEG = 1.0  # two views: a part tilted out of the grasp plane by more is rejected (TILTED)
VIEW_PIN_KEYS = tuple(VIEW.fields["pins"].item.fields)  # what a further view keeps of each pin (its look)


BUILD_STAGES = ("load", "segmentation", "pose_selection", "templates", "finger_mask", "pin_models", "bundle_write")


class StageClock:
    """Wall time per build stage (s) and one progress bar over ``BUILD_STAGES`` (on a terminal only).

    One clock runs from the CLI's CAD loading to the bundle write, so the table holds the whole build.
    """

    def __init__(self, *, show_progress: bool = False):
        self.stages_s = {name: 0.0 for name in BUILD_STAGES}
        self._t0 = time.perf_counter()
        self._bar = progress(BUILD_STAGES, desc="build", enabled=show_progress)
        self._steps = iter(self._bar)

    @contextmanager
    def stage(self, name: str):
        next(self._steps, None)
        if hasattr(self._bar, "set_postfix_str"):
            self._bar.set_postfix_str(name.replace("_", " "))
        t = time.perf_counter()
        try:
            yield
        finally:
            self.stages_s[name] += time.perf_counter() - t

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self) -> dict:
        """Stop the bar; the stage times with ``total`` (since the clock started)."""
        if hasattr(self._bar, "close"):
            self._bar.close()
        return {**self.stages_s, "total": time.perf_counter() - self._t0}


def stage_table(stages_s: dict) -> str:
    """The per-stage timing table (the paper's Table II), seconds."""
    rows = [f"  {name.replace('_', ' '):<15} {stages_s[name]:7.2f} s" for name in (*BUILD_STAGES, "total") if name in stages_s]
    return "\n".join(["set-up time per stage:", *rows])


@dataclass
class BuildReport:
    bundle: Path
    part_id: str
    version: int
    pose: str
    selection: PoseSelection
    stages_s: dict = field(default_factory=dict)
    templates: int = 0
    model_points: int = 0
    angle_step_deg: float = 0.0
    sheet: Path | None = None
    signed: bool = False
    uninspected_pins: list = field(default_factory=list)
    poor_pins: list = field(default_factory=list)  # PinQuality built with allow_poor_pins
    warnings: list = field(default_factory=list)

    def to_dict(self) -> dict:
        return {
            "bundle": str(self.bundle),
            "part_id": self.part_id,
            "version": self.version,
            "inspection_pose": self.pose,
            "pose_selection": self.selection.to_dict(),
            "preview_sheet": None if self.sheet is None else str(self.sheet),
            "uninspected_pins": self.uninspected_pins,
            "poor_pins": [p.to_dict() for p in self.poor_pins],
            "signed": self.signed,
            "stages_s": {k: round(v, 3) for k, v in self.stages_s.items()},
            "templates": self.templates,
            "model_points": self.model_points,
            "angle_step_deg": round(self.angle_step_deg, 4),
            "warnings": self.warnings,
        }

    def text(self) -> str:
        lines = [f"wrote {self.bundle} ({self.part_id} v{self.version}{', signed' if self.signed else ''}, "
                 f"pose {self.pose}, {self.templates} templates, {self.model_points} model points)",
                 self.selection.table()]
        if self.sheet is not None:
            lines.append(f"preview sheet: {self.sheet}")
        lines.append(stage_table(self.stages_s))
        return "\n".join(lines + [f"warning: {w}" for w in self.warnings])


def separate_pins(part: PartMesh) -> PartMesh:
    """The part with every pin on vertices of its own (copies where a pin face shares one with
    another face): a segmented CAD mesh is one connected surface, but the set-up simulation bends
    each pin rigidly about its base.  Positions and normals are unchanged, so renders are too."""
    vertices, normals, faces = [part.vertices_mm], [part.vertex_normals], part.faces.copy()
    count = len(part.vertices_mm)
    for p in part.pins:
        mine = part.face_labels == p.index
        shared = np.intersect1d(np.unique(faces[mine]), np.unique(faces[~mine]))
        if not shared.size:
            continue
        remap = np.arange(len(part.vertices_mm))
        remap[shared] = np.arange(count, count + len(shared))
        faces[mine] = remap[part.faces[mine]]
        vertices.append(part.vertices_mm[shared])
        normals.append(None if part.vertex_normals is None else part.vertex_normals[shared])
        count += len(shared)
    if count == len(part.vertices_mm):
        return part
    normals = None if part.vertex_normals is None else np.concatenate(normals)
    return replace(part, vertices_mm=np.concatenate(vertices), faces=faces, vertex_normals=normals)


def _projected_radius_px(part: PartMesh, cell: Cell, pose: InspectionPose, grasp: Grasp) -> float:
    """Largest image distance of a part vertex from the projected grasp origin (rotation centre)."""
    cam = cell.camera
    uv = cam.project(T.apply(pose.cam_T_g @ grasp.g_T_obj, part.vertices_mm))
    centre = cam.project(T.apply(pose.cam_T_g, np.zeros((1, 3))))[0]
    return float(np.max(np.linalg.norm(uv - centre, axis=1)))


def search_window(part: PartMesh, cell: Cell, pose: InspectionPose, grasp: Grasp, *, dtheta_deg: float) -> list[int]:
    """(u0, v0, u1, v1) pixels holding the part for every in-hand state of the range, plus a margin."""
    r = cell.in_hand_range
    lo, hi = np.array([np.inf, np.inf]), np.array([-np.inf, -np.inf])
    for s in range_corners(r.dx_mm, r.dy_mm, dtheta_deg):
        uv = cell.camera.project(T.apply(pose.cam_T_g @ s.g_T_obj(grasp), part.vertices_mm))
        lo, hi = np.minimum(lo, uv.min(axis=0)), np.maximum(hi, uv.max(axis=0))
    w, h = cell.camera.size
    u0, v0 = np.maximum(np.floor(lo) - WINDOW_MARGIN_PX, 0).astype(int)
    u1, v1 = np.minimum(np.ceil(hi) + WINDOW_MARGIN_PX, (w, h)).astype(int)
    return [int(u0), int(v0), int(u1), int(v1)]


def finger_mask(cell: Cell, pose: InspectionPose, grasp: Grasp, renderer: Renderer) -> np.ndarray:
    """(H, W) bool: the projected fingers plus a margin; model points there count as unseen."""
    fingers = finger_mesh(cell.gripper, grasp.gap_mm)
    result = renderer.render([RenderItem(fingers, pose.cam_T_g)], lighting=cell.lighting)
    mask = (result.face_id >= 0).astype(np.uint8)
    k = 2 * FINGER_MARGIN_PX + 1
    return cv2.dilate(mask, np.ones((k, k), np.uint8)).astype(bool)


def part_id_from_name(name: str) -> str:
    """A store-safe part id from any name (a file's stem with spaces, brackets, accents...): every run of
    other characters becomes '_', leading dots and separators go, at most 64 characters."""
    import re

    part_id = re.sub(r"[^A-Za-z0-9_.-]+", "_", name).lstrip("._-")[:64].rstrip("._-")
    return part_id or "part"


def check_part_id(part_id: str) -> str:
    """``part_id`` if the device's store can hold it, else a one-line UserError (before any work)."""
    from service.bundle.contract import part_id_problem

    problem = part_id_problem(part_id)
    if problem:
        raise UserError(f"--part-id {problem}; e.g. {part_id_from_name(str(part_id))!r}")
    return part_id


def build_bundle(
    part: PartMesh,
    cell: Cell,
    grasp: Grasp,
    out: str | Path,
    *,
    pose_name: str | None = None,
    part_id: str | None = None,
    version: int | None = None,
    cad_file: Path | None = None,
    hole_diameter_mm: float | dict | None = None,
    turn_range_deg: float | None = None,
    allow_occluded: bool = False,
    allow_poor_pins: bool = False,
    signing_key: bytes | None = None,
    sheet_png: str | Path | None = None,
    clock: StageClock | None = None,
    warnings: list | None = None,
    views: int = 1,
    max_tilt_deg: float = DEFAULT_MAX_TILT_DEG,
) -> BuildReport:
    """Build and write a bundle; returns the report with per-stage timings (seconds).

    ``pose_name`` None: the cell's candidate poses are compared (``select_pose``); a name forces that
    pose (its visibility is still measured).  A pose that does not show every pin against background
    is refused (UserError) unless ``allow_occluded``, which marks those pins ``inspect: false``.
    A pose whose predicted guard band leaves an inspected pin less than half its allowed deviation is
    refused unless ``allow_poor_pins`` (then the report lists those pins).
    ``version`` None: one more than the bundle already at ``out`` if it is of the same part, else 1.
    The preview sheet of the candidates goes to ``sheet_png`` (default: next to the bundle), also
    when the build is refused, so that the engineer sees why.
    ``views`` 2: the pair of poses ``view_pairs`` ranks first (``pose_name``: "a,b" forces a pair), each
    with its own templates, finger mask, window and pin models; the device then estimates the tilt out
    of the grasp plane and rejects a part tilted by more than ``max_tilt_deg``.
    """
    if max_tilt_deg <= 0:
        raise UserError(f"--max-tilt-deg must be > 0, got {max_tilt_deg}")
    out = Path(out)
    clock = clock or StageClock()
    warnings = list(warnings or [])
    if not part.pins:
        raise UserError(f"{part.name}: no pins found; a bundle without pins would accept every part")
    pins = pins_with_limits(part, hole_diameter_mm)
    part_id = check_part_id(part_id) if part_id else part_id_from_name(part.name)
    version = _next_version(out, part_id, warnings) if version is None else int(version)
    if version < 1:
        raise UserError(f"version must be >= 1, got {version}")
    sheet_png = Path(sheet_png) if sheet_png is not None else out.with_name(out.stem + ".poses.png")
    for folder in {out.parent, sheet_png.parent}:
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise UserError(f"{folder}: cannot create the output folder ({exc.strerror or exc})") from None
    with Renderer(cell.camera) as renderer:
        with clock.stage("pose_selection"):
            selection = select_pose(part, cell, grasp, pose_name=pose_name, turn_range_deg=turn_range_deg, pins=pins,
                                    views=views)
            write_sheet(selection, sheet_png)
        occluded = _check_visibility(selection, part, grasp, sheet_png, allow_occluded, warnings)
        poor = _check_quality(selection, part, sheet_png, allow_poor_pins, warnings)
        built = [_build_view(part, cell, grasp, cell.pose(name), selection, renderer, clock)
                 for name in (selection.views or (selection.chosen,))]

    with clock.stage("bundle_write"):
        first = built[0]
        pose = first.pose
        inspection = dict(first.inspection)
        if len(built) > 1:
            inspection["vector_guard_band_mm"] = float(selection.chosen_pair.vector_guard_band_mm)
            inspection["max_tilt_deg"] = float(max_tilt_deg)
            inspection["rule"] = ("reject the part when a pin's tip deviation vector, solved in the plane across the pin "
                                  "from every view's deviation across its line of sight, is longer than its allowed "
                                  "deviation (hole - pin) / 2 minus the vector guard band, a checked pin cannot be "
                                  "observed, or the part is tilted out of the grasp plane by more than max_tilt_deg")
        manifest = {
            "schema_version": SCHEMA_VERSION,
            "part": {"id": part_id, "version": version, "name": part.name},
            "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "tool_version": __version__,
            "cad": None if cad_file is None else {"file": Path(cad_file).name,
                                                  "sha256": hashlib.sha256(Path(cad_file).read_bytes()).hexdigest()},
            "camera": cell.camera.to_dict(),
            "inspection_pose": {"name": pose.name, "camera_id": pose.camera_id, "cam_T_g": pose.cam_T_g.tolist(),
                                "selection": _selection_summary(selection)},
            "views": [{"name": v.pose.name, "camera_id": v.pose.camera_id, "camera": cell.camera.to_dict(),
                       "cam_T_g": v.pose.cam_T_g.tolist(), "window": v.window,
                       "guard_band_mm": v.inspection["guard_band_mm"], "setup": v.inspection["setup"],
                       "pins": [{k: p[k] for k in VIEW_PIN_KEYS if k in p} for p in v.pins]}
                      for v in built[1:]] or None,
            "grasp": {
                "g_T_obj": grasp.g_T_obj.tolist(),
                "gap_mm": float(grasp.gap_mm),
                "tcp_T_g": None if cell.tcp_T_g is None else np.asarray(cell.tcp_T_g).tolist(),
            },
            "search": {
                "dx_mm": cell.in_hand_range.dx_mm,
                "dy_mm": cell.in_hand_range.dy_mm,
                "dtheta_deg": cell.in_hand_range.dtheta_deg,
                "angle_step_deg": first.step,
                "coarse_level": COARSE_LEVEL,
                "min_score": MIN_SCORE,
                "window": first.window,
            },
            "pins": first.pins,
            "body_outline": [piece.tolist() for piece in body_outline(part)] or None,
            "inspection": inspection,
        }
        for v in built:
            _within_the_device_caps(part_id, v)
        arrays = {view_array_name(k, name): a for k, v in enumerate(built) for name, a in v.arrays.items()}
        path = write_bundle(out, _plain(manifest), arrays, preview_png=png_bytes(selection.chosen_candidate.tile),
                            signing_key=signing_key)
    return BuildReport(bundle=path, part_id=part_id, version=version, pose=" + ".join(v.pose.name for v in built),
                       selection=selection, stages_s=clock.close(), templates=first.templates,
                       model_points=first.model_points, angle_step_deg=first.step, sheet=sheet_png, signed=signing_key is not None,
                       uninspected_pins=sorted(occluded), poor_pins=poor, warnings=warnings)


def _within_the_device_caps(part_id: str, view: "_View") -> None:
    """``UserError`` (one line, before anything is written) when a view's templates hold more model points than
    the device runs within its cycle and memory (``contract.SYMBOL_LIMITS``, ``MAX_TEMPLATE_POINTS``)."""
    total = len(view.arrays["tmpl_points_obj"])
    widest = int(np.diff(view.arrays["tmpl_offsets"]).max(initial=0))
    for what, n, limit in (("model points", total, SYMBOL_LIMITS["N"]), ("model points in one template", widest, MAX_TEMPLATE_POINTS)):
        if n > limit:
            raise UserError(f"{part_id}: view {view.pose.name}: {n:,} {what}, more than the {limit:,} the device runs within its "
                            f"cycle: the mesh's outline is too detailed (simplify the mesh: fewer, larger faces)")


@dataclass(frozen=True)
class _View:
    """One view's part of the bundle: its pose, arrays (plain names), window, pins with their looks, inspection."""

    pose: InspectionPose
    arrays: dict
    window: list
    step: float
    pins: list
    inspection: dict
    templates: int
    model_points: int


def _build_view(part: PartMesh, cell: Cell, grasp: Grasp, pose: InspectionPose, selection: PoseSelection,
                renderer: Renderer, clock: StageClock) -> _View:
    """Templates, finger mask, search window and pin models of one chosen view."""
    with clock.stage("templates"):
        radius = _projected_radius_px(part, cell, pose, grasp)
        step = angle_step_deg(radius, level=COARSE_LEVEL)
        half = cell.in_hand_range.dtheta_deg + step
        n = int(np.ceil(half / step))
        angles = np.arange(-n, n + 1) * step
        templates = build_templates(part, cell.camera, pose.cam_T_g, grasp.g_T_obj, angles,
                                    lighting=cell.lighting, renderer=renderer)
    with clock.stage("finger_mask"):
        mask = finger_mask(cell, pose, grasp, renderer)
        window = search_window(part, cell, pose, grasp, dtheta_deg=cell.in_hand_range.dtheta_deg + step)
    with clock.stage("pin_models"):  # built by the selection's prediction for this very pose
        candidate = next(c for c in selection.candidates if c.name == pose.name)
        pins, inspection = candidate.quality.models
    arrays = templates.arrays()
    arrays["finger_mask_bits"] = np.packbits(mask.ravel())
    return _View(pose, arrays, window, step, pins, inspection, len(angles), int(len(templates.points_obj)))


def _check_visibility(selection: PoseSelection, part: PartMesh, grasp: Grasp, sheet: Path, allow_occluded: bool,
                      warnings: list) -> set[int]:
    """The pins left uninspected (``allow_occluded``: those no in-hand state shows), or a UserError for a
    pose that hides a pin over most of the in-hand range (also with ``allow_occluded`` when some state
    shows that pin: it would reject most parts).  Pins hidden only in some states stay inspected: the
    device finds them hidden in those frames and rejects the part as not observable (a warning says so)."""
    partly = [p for p in selection.partly_hidden() if p.seen >= MOSTLY_SEEN]
    if partly:
        warnings.append("pins hidden in part of the in-hand range, checked wherever seen (a frame that hides one "
                        "rejects the part as not observable): " + ", ".join(
                            f"pin {p.index} seen in {100 * p.seen:.0f} %" for p in partly))
    problem = selection.problem()
    if problem is None:
        return set()
    if selection.chosen is None:
        raise UserError(f"grasp {grasp.source}: {problem} (preview {sheet})")
    never = set(selection.unseen_pins())
    rarely = sorted(set(selection.occluded_pins()) - never)
    if not allow_occluded:
        raise UserError(f"{part.name}: {problem}; preview {sheet}; --allow-occluded builds anyway"
                        + (" if only pins that no in-hand state shows are hidden, and leaves those uninspected" if rarely
                           else ", without inspecting those pins"))
    if rarely:
        raise UserError(f"{part.name}: {problem}; preview {sheet}; --allow-occluded leaves out only pins that no in-hand "
                        f"state shows, and pin{'s' if len(rarely) > 1 else ''} {', '.join(map(str, rarely))} "
                        f"{'are' if len(rarely) > 1 else 'is'} seen in some: such a bundle would reject most parts")
    if len(never) == len(part.pins):
        raise UserError(f"{part.name}: {problem}; no pin is seen in any in-hand state, and a bundle that inspects none "
                        "would accept every part")
    warnings.append(f"{problem}: pins {', '.join(map(str, sorted(never)))} are not inspected (inspect: false)")
    return never


def _check_quality(selection: PoseSelection, part: PartMesh, sheet: Path, allow_poor_pins: bool,
                   warnings: list) -> list:
    """The chosen pose's poor pins (``allow_poor_pins``), or a UserError: such a bundle rejects straight
    parts, or every part, by construction."""
    problem = selection.quality_problem()
    if problem is None:
        return []
    if not allow_poor_pins:
        raise UserError(f"{part.name}: {problem}; --allow-poor-pins builds anyway; preview {sheet}")
    warnings.append(f"built with --allow-poor-pins: {problem}")
    return selection.poor_pins()


def _plain(x):
    """The manifest with numpy scalars as Python numbers: safe YAML holds plain types only, and the
    stages hand back numpy results."""
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    return x.item() if isinstance(x, np.generic) else x


def _selection_summary(selection: PoseSelection) -> dict:
    """What the manifest keeps of the pose selection: each candidate's status and worst-pin score."""
    return {
        "forced": selection.forced,
        "turn_range_deg": float(max(abs(selection.angles_deg[0]), abs(selection.angles_deg[-1]))),
        "candidates": [{"name": c.name, "status": c.status, "score": round(c.score, 4), "complete": c.complete}
                       for c in selection.candidates],
        **({"pair": selection.chosen_pair.to_dict()} if selection.chosen_pair is not None else {}),
    }


def _next_version(out: Path, part_id: str, warnings: list) -> int:
    """One more than the bundle at ``out`` when it holds the same part; 1 (with a warning) otherwise."""
    if not out.exists():
        return 1
    try:
        old = read_bundle(out)
    except BundleError as e:
        warnings.append(f"replaces {out}, which is not a readable bundle ({e})")
        return 1
    if old.part_id != part_id:
        warnings.append(f"replaces {out}, a bundle of part '{old.part_id}' version {old.version}")
        return 1
    return old.version + 1


def load_signing_key(path: str | Path) -> bytes:
    """Raw 32-byte ed25519 private key from a key file: 64 hex digits (``pinspect-setup keygen``) or PEM (PKCS#8)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise UserError(f"{path}: cannot read the signing key ({e.strerror or e})") from None
    text = data.decode("ascii", errors="replace").strip()
    if "-----BEGIN" in text:
        from cryptography.hazmat.primitives import serialization
        from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

        try:
            key = serialization.load_pem_private_key(data, password=None)
        except (ValueError, TypeError) as e:
            raise UserError(f"{path}: not a readable unencrypted PEM private key ({e})") from None
        if not isinstance(key, Ed25519PrivateKey):
            raise UserError(f"{path}: the PEM key is not an ed25519 key")
        raw = serialization.Encoding.Raw
        return key.private_bytes(raw, serialization.PrivateFormat.Raw, serialization.NoEncryption())
    key = hex_key(text)
    if key is None:
        raise UserError(f"{path}: expected an ed25519 private key as 64 hex digits or PEM")
    return key


def hex_key(text: str) -> bytes | None:
    """The raw 32-byte ed25519 key written as 64 hex digits (how keys are kept), or None."""
    try:
        key = bytes.fromhex(text.strip())
    except ValueError:
        return None
    return key if len(key) == 32 else None


def write_key_pair(path: str | Path) -> tuple[Path, Path, str]:
    """New ed25519 key pair: private key (hex, mode 0600) at ``path``, public key (hex) at ``path``.pub.

    Returns (private path, public path, public hex for the device's ``bundles.trusted_keys``).
    An existing key file is never replaced.
    """
    path = Path(path)
    public_path = path.with_name(path.name + ".pub")
    for p in (path, public_path):
        if p.exists():
            raise UserError(f"{p}: exists; a key file is never overwritten (choose another name)")
    private, public = generate_key_pair()
    old = os.umask(0o077)  # the private key is never readable by others, not even as a temp file
    try:
        atomic_write(path, private.hex().encode() + b"\n")
    finally:
        os.umask(old)
    atomic_write(public_path, public.hex().encode() + b"\n")
    return path, public_path, public.hex()
