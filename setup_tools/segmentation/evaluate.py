"""Scoring segmentation against labelled clouds: point accuracy, pin precision / recall, IoU, exact counts.

A predicted pin matches a true pin when their point sets (on the labelled cloud)
overlap with IoU >= ``IOU_MATCH``; each is matched at most once, best IoU first.
Precision = matched / predicted pins, recall = matched / true pins, pooled over
models; per-pin IoU = the mean over true pins of the IoU with their match (0 when
unmatched); a pin spans two leads when it holds >= 10 % of the points of each of two true pins;
exact count = the share of models for which segmentation returns as many pins as the
labelled mesh has (counted on the mesh, not the cloud: a thin tail on a large model may get no cloud point).
The vendor-like meshes (``vendor``) are scored the same way, on a cloud sampled on the vendor mesh itself.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

IOU_MATCH = 0.5
SPAN_SHARE = 0.1


@dataclass(frozen=True)
class ModelScore:
    name: str
    group: str
    points: int
    correct: int
    true_pins: int
    predicted_pins: int
    matched: int
    iou_sum: float
    seconds: float
    pins_found: int  # pins segment_part returned
    pins_labelled: int  # pin instances of the labelled mesh
    spanning: int = 0  # predicted pins holding two true pins (spanning_pins)

    def to_dict(self) -> dict:
        return {"name": self.name, "group": self.group, "accuracy": round(self.correct / self.points, 5),
                "true_pins": self.true_pins, "predicted_pins": self.predicted_pins, "matched": self.matched,
                "pins_found": self.pins_found, "pins_labelled": self.pins_labelled, "spanning": self.spanning,
                "seconds": round(self.seconds, 3)}


def score_points(truth: np.ndarray, predicted: np.ndarray) -> tuple[int, int, int, int, float]:
    """(correct points, true pins, predicted pins, matched pins, sum of matched IoU) for one cloud.

    ``truth`` and ``predicted``: (N,) instance per point, 0 = body.  Correct = pin/body agree.
    """
    correct = int(np.count_nonzero((truth > 0) == (predicted > 0)))
    t_ids = np.unique(truth[truth > 0])
    p_ids = np.unique(predicted[predicted > 0])
    pairs = []
    for t in t_ids:
        tm = truth == t
        for p in np.unique(predicted[tm & (predicted > 0)]):
            pm = predicted == p
            pairs.append((np.count_nonzero(tm & pm) / np.count_nonzero(tm | pm), t, p))
    used_t, used_p, iou_sum = set(), set(), 0.0
    for iou, t, p in sorted(pairs, reverse=True):
        if iou >= IOU_MATCH and t not in used_t and p not in used_p:
            used_t.add(t)
            used_p.add(p)
            iou_sum += iou
    return correct, len(t_ids), len(p_ids), len(used_t), iou_sum


def spanning_pins(truth: np.ndarray, predicted: np.ndarray, *, share: float = SPAN_SHARE) -> int:
    """Predicted pins that hold at least ``share`` (and 2 points) of each of two or more true pins: one pin
    found for two leads.  ``truth`` and ``predicted`` as for :func:`score_points`."""
    t_ids, t = np.unique(truth, return_inverse=True)
    p_ids, p = np.unique(predicted, return_inverse=True)
    table = np.zeros((len(t_ids), len(p_ids)), dtype=np.int64)
    np.add.at(table, (t.reshape(-1), p.reshape(-1)), 1)
    table = table[t_ids > 0][:, p_ids > 0]
    holds = (table >= 2) & (table >= share * table.sum(axis=1, keepdims=True))
    return int(np.count_nonzero(holds.sum(axis=0) >= 2))


def summarise(scores: list) -> dict:
    """Pooled metrics over ``scores`` (ModelScore list)."""
    if not scores:
        return {"models": 0}
    points = sum(s.points for s in scores)
    true_pins = sum(s.true_pins for s in scores)
    predicted = sum(s.predicted_pins for s in scores)
    matched = sum(s.matched for s in scores)
    seconds = np.array([s.seconds for s in scores])
    return {
        "models": len(scores),
        "point_accuracy": round(sum(s.correct for s in scores) / points, 5),
        "pin_precision": round(matched / predicted, 5) if predicted else None,
        "pin_recall": round(matched / true_pins, 5) if true_pins else None,
        "pin_iou": round(sum(s.iou_sum for s in scores) / true_pins, 5) if true_pins else None,
        "exact_count_rate": round(float(np.mean([s.pins_found == s.pins_labelled for s in scores])), 5),
        "pins_spanning_two_leads": sum(s.spanning for s in scores),
        "true_pins": true_pins,
        "seconds_median": round(float(np.median(seconds)), 3),
        "seconds_max": round(float(seconds.max()), 3),
        "parts_over_1s": int(np.count_nonzero(seconds > 1.0)),  # the budget per part (issue 15; 2 s in issue 3)
    }


def evaluate_model(name: str, part, pin_count: int, cloud: dict, *, group: str, **segment_options) -> ModelScore:
    """Segment ``part`` (an unlabelled PartMesh) and score it on its labelled ``cloud`` (points_mm, instance,
    face_index on ``part``) and against the ``pin_count`` of its labelled mesh."""
    from setup_tools.segmentation.instances import segment_part

    seg = segment_part(part, **segment_options)
    predicted = seg.point_labels(cloud["points_mm"], cloud["face_index"])
    correct, true_pins, predicted_pins, matched, iou_sum = score_points(cloud["instance"], predicted)
    return ModelScore(name, group, len(predicted), correct, true_pins, predicted_pins, matched, iou_sum,
                      seg.seconds, len(seg.pins), pin_count, spanning_pins(cloud["instance"], predicted))


def evaluate_split(split: dict, *, cache_dir: Path, show_progress: bool = True, **segment_options) -> dict:
    """Metrics on the split's KiCad test models, on their vendor-like meshes (``vendor``), and on the
    procedural test parts, with per-model rows.

    Needs the clouds and vendor meshes written by ``dataset.build_dataset`` (UserError naming the first
    missing one).
    """
    from service.core.errors import UserError
    from setup_tools.progress import progress
    from setup_tools.segmentation.dataset import kicad_model, procedural_model, procedural_test_parts, split_models
    from setup_tools.segmentation.vendor import VendorModel

    def labelled(load, name, group):
        model = load()
        if not model.labelled:
            return None
        cloud_path = cache_dir / "clouds" / group / f"{name}.npz"
        if not cloud_path.exists():
            raise UserError(f"{cloud_path}: no labelled cloud; run 'pinspect-setup dataset' first")
        return model.name, model.part(), model.pin_count, dict(np.load(cloud_path))

    def vendor(lib, name):
        path = cache_dir / "vendor" / lib / f"{name}.npz"
        if not path.exists():
            raise UserError(f"{path}: no vendor-like mesh; run 'pinspect-setup dataset' first")
        model = VendorModel.from_npz(path)
        return (model.name, model.part, model.pin_count, model.cloud) if model.labelled else None

    jobs = [(lib, lambda lib=lib, path=path: labelled(lambda: kicad_model(lib, path, cache_dir=cache_dir),
                                                      path.stem, lib)) for lib, path in split_models(split, "test")]
    jobs += [(f"vendor/{lib}", lambda lib=lib, path=path: vendor(lib, path.stem)) for lib, path in split_models(split, "test")]
    jobs += [("procedural", lambda part=part: labelled(lambda: procedural_model(part), part.name, "procedural"))
             for part in procedural_test_parts()]
    scores = []
    for group, load in progress(jobs, desc="evaluating", enabled=show_progress):
        job = load()
        if job is not None:
            name, part, pin_count, cloud = job
            scores.append(evaluate_model(name, part, pin_count, cloud, group=group, **segment_options))
    kicad = [s for s in scores if s.group not in ("procedural",) and not s.group.startswith("vendor/")]
    vendor_scores = [s for s in scores if s.group.startswith("vendor/")]
    procedural = [s for s in scores if s.group == "procedural"]
    key_parts = [s for s in procedural if s.name.startswith(("led5mm", "header_", "dsub9"))]
    by_library = {lib: summarise([s for s in kicad if s.group == lib]) for lib in sorted({s.group for s in kicad})}
    return {
        "kicad_test": summarise(kicad),
        "vendor_test": summarise(vendor_scores),
        "procedural": summarise(procedural),
        "procedural_led_header_dsub": summarise(key_parts),
        "by_library": by_library,
        "vendor_by_library": {lib: summarise([s for s in vendor_scores if s.group == f"vendor/{lib}"])
                              for lib in by_library},
        "models": [s.to_dict() for s in scores],
    }


def random_placement(rng: np.random.Generator, size_mm: float) -> np.ndarray:
    """4x4 a_T_obj: a uniformly random turn (about any axis) and an offset of up to ``size_mm`` per axis."""
    from scipy.spatial.transform import Rotation

    a_T_obj = np.eye(4)
    a_T_obj[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    a_T_obj[:3, 3] = rng.uniform(-size_mm, size_mm, 3)
    return a_T_obj


def truth_pins(model) -> list:
    """The pins of a labelled KiCad model (``dataset.LabelledModel``) as (base, tip, width), fitted
    to the faces of its lead solids below the cut (whole STEP faces: the solid's own, clipped at ``cut_z``:
    the lead as it sticks out, which is what segmentation finds and the device inspects; a lead modelled as
    one solid with the body, as a KiCad MKT capacitor's, is no lead above it), with the same fit as
    segmentation (``instances.pin_geometry``): the truth for axes and widths (a lead jogged in the CAD, as a
    TO-220-11's, has no one axis: its figure says so)."""
    from trimesh.intersections import slice_faces_plane

    from setup_tools.segmentation.instances import pin_geometry

    centre = model.vertices_mm.mean(axis=0)
    pins = []
    for k in range(1, model.pin_count + 1):
        vertices, faces, _ = slice_faces_plane(model.vertices_mm, model.faces[model.face_instance == k],
                                               np.array([0.0, 0.0, -1.0]), np.array([0.0, 0.0, model.cut_z]))
        tri = vertices[faces]
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        if not len(tri) or area.sum() <= 0:
            continue
        pins.append(pin_geometry(tri, area, centre))
    return pins


def pin_errors(pins, truth: list) -> tuple[list, list]:
    """(axis errors deg, width errors mm) of ``pins`` against ``truth`` ((base, tip, width) list, same frame),
    each true pin matched to the found pin whose axis line passes closest to its tip."""
    angles, widths = [], []
    for base, tip, width in truth:
        axis = (tip - base) / np.linalg.norm(tip - base)
        if not pins:
            break
        gap = [np.linalg.norm(np.cross(tip - p.base_mm, p.axis)) for p in pins]
        pin = pins[int(np.argmin(gap))]
        angles.append(float(np.degrees(np.arccos(np.clip(pin.axis @ axis, -1.0, 1.0)))))
        widths.append(abs(pin.diameter_mm - width))
    return angles, widths
