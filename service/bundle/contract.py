"""The bundle contract: every manifest section and array the device reads, declared once.

The bundle is the only thing the workstation hands the device, so both halves go through this
module: the build writes through it (``write_bundle`` checks the manifest and arrays before a byte
is written) and the device checks every bundle against it before use (``read_bundle``,
``pinspect bundle verify``).  A bundle the device cannot run is refused with one line naming the
missing or wrong key or array, never a ``KeyError`` in the middle of an inspection.

Manifest sections are ``service.core.config_schema`` trees (unknown keys refused, numbers finite);
arrays are ``ArraySpec`` rows whose shapes use symbols resolved per bundle (T templates, N model
points, ...).

Schema history (a change of a declared section or array is a new ``SCHEMA_VERSION``):

1. the first bundles (manifest built ad hoc, read key by key);
2. this declared contract; the unused ``tmpl_level0_*`` arrays dropped; each pin's bar template
   and view-aware bar model instead of ``bar_shift``;
3. views: ``inspection_pose.camera_id``, an optional ``views`` list (the second and later inspection
   views, each with its camera, pose, search window, per-pin look and guard band; its arrays are the
   first view's names prefixed ``view{k}_``), ``inspection.vector_guard_band_mm`` (the circle rule's
   guard band over all views) and ``inspection.max_tilt_deg``.  Schema 2 bundles (one view) still load.
4. ``commissioning`` (what the cell's own frames taught, and from which frames) and ``body_outline``;
5. what commissioning may set beside the look: ``inspection.pin_reference`` (each pin read against the
   pose, or against the other pins' common shift) and ``search.second_search_below`` (the score under which
   the whole-pin second search runs, learned from the cell's good parts).  Older schemas read as "pose" and
   the matcher's own threshold.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from service.core.config_schema import ConfigError, ListOf, Section, Value, non_negative, positive, validate
from service.core.transforms import is_rigid
from service.vision.pins.metric import PIN_REFERENCES
from service.vision.pins.scores import METHODS

SCHEMA_VERSION = 5
READABLE_SCHEMAS = (2, 3, 4, 5)  # a schema 2 bundle is a one-view bundle of schema 3, a schema 3 one uncommissioned
MAX_VIEWS = 3  # views per bundle (the first included): 17 arrays each fit the archive's member cap

# pyramid levels of the matcher's coarse and mid searches (level L: 1/2^L resolution); the build
# thins its search templates to these levels' pixel spacing
COARSE_LEVEL = 2
MID_LEVEL = 1
SEARCH_LEVELS = (COARSE_LEVEL, MID_LEVEL)

# Caps that bound the time and memory a hostile bundle can cost the device, checked before the
# thing they bound is built (sizes from the zip directory, YAML on the parser's events, arrays on
# their .npy headers).  Real bundles (LED, DE-9): 1.2-1.6 MB inflated, largest array 0.26 MB,
# manifest 3-12 KB of 300-1,000 YAML nodes, 5 levels deep, T = 15-25 templates, N = 14-21k points.
MAX_MANIFEST_BYTES = 4 * 2**20
MAX_MANIFEST_NODES = 50_000  # scalars, lists and mappings: composing is what costs time
MAX_MANIFEST_DEPTH = 16
MAX_ARRAY_BYTES = 32 * 2**20  # one inflated member
MAX_INFLATED_BYTES = 64 * 2**20  # all members inflated together (and the archive file itself)
MAX_PREVIEW_BYTES = 8 * 2**20
MAX_IMAGE_SIDE = 8192  # px; also the largest frame a file camera decodes without a recipe
MAX_PINS = 128  # the PIN_OK bitmap's capacity
MAX_PART_VERSION = 2**31 - 1  # an ordinary integer: 10**30 would still name a file, but no register or int32 holds it
# What the device runs within its cycle (timeouts.inspect_s, 2 s) and memory (the daemon <= 300 MB RSS), measured
# with the LED bundle scaled (docs/device.md "Bundle and health hardening"): memory grows ~1.1 KB per model point
# (the part model and the coarse plan), 83k points 233 MB and 207k 388 MB peak for a one-shot `pinspect inspect`
# (the daemon's compiled kernels add ~150 MB); cycle time with a template's points, 8,830 a template 0.4-0.7 s,
# 33,554 3.9-5.4 s; 1,000 templates 1.2-2.9 s and 1.16 GB.  The caps are 3-5x the real bundles' figures.
SYMBOL_LIMITS = {"T": 128, "N": 65_536, "M": 32_768}
MAX_TEMPLATE_POINTS = 8_192  # one template's model points: what one refinement fits (OpenCV's remap stops at 32,767)
_PART_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


def part_id_problem(part_id) -> str | None:
    """A part id names a folder in the device's store: letters, digits, ``_.-``, not starting with a dot."""
    if isinstance(part_id, str) and _PART_ID.match(part_id):
        return None
    return f"{part_id!r} is not usable as a store name (letters, digits, _ . -; at most 64)"


def _unit_interval(v) -> str | None:
    return None if 0.0 <= v <= 1.0 else f"must be within 0..1, got {v}"


def _window(v) -> str | None:
    u0, v0, u1, v1 = v
    return None if u1 > u0 and v1 > v0 and min(v) >= 0 else f"must be [u0, v0, u1, v1] with u1 > u0 >= 0, v1 > v0 >= 0, got {v}"


def _polarity(v) -> str | None:
    return None if v in (1, -1) else f"must be 1 (pin brighter than its surround) or -1 (darker), got {v}"


def _image_side(v) -> str | None:
    return None if 0 < v <= MAX_IMAGE_SIDE else f"must be 1..{MAX_IMAGE_SIDE} px, got {v}"


def _rigid(v) -> str | None:
    return None if is_rigid(np.asarray(v), atol=1e-4) else "must be a rigid transform (orthonormal rotation, last row 0 0 0 1)"


_NUMBER = Value("number")
_TEXT = Value("str")
_MATRIX4 = Value("matrix", length=4, check=_rigid)

CAMERA = Section({
    "width": Value("int", check=_image_side, doc="image width, px"),
    "height": Value("int", check=_image_side, doc="image height, px"),
    "fx": Value("number", check=positive, doc="focal length, px"),
    "fy": Value("number", check=positive, doc="focal length, px"),
    "cx": Value("number", doc="principal point u, px"),
    "cy": Value("number", doc="principal point v, px"),
    "dist": Value("vector", doc="OpenCV distortion coefficients"),
    "rms_px": Value("number", None, check=non_negative, doc="RMS error of the intrinsics calibration, px"),
})

PIN = Section({
    "index": Value("int", check=non_negative, doc="pin number, as the PIN_OK bitmap counts"),
    "base_mm": Value("vector", length=3, doc="where the pin leaves the body, object frame, mm"),
    "tip_mm": Value("vector", length=3, doc="pin tip, object frame, mm"),
    "diameter_mm": Value("number", check=positive),
    "hole_diameter_mm": Value("number", check=positive),
    "allowed_deviation_mm": Value("number", check=positive, doc="hole clearance (hole - pin) / 2"),
    "inspect": Value("bool", True, doc="false: no inspection pose sees the pin; reported, never checked"),
    "visibility": Value("number", None, check=_unit_interval, doc="share seen against background at set-up"),
    "bar_polarity": Value("int", 1, check=_polarity),
    "bar_width_mm": Value("number", None, check=positive, doc="the pin's bar width at half height"),
    "bar_contrast": Value("number", None, check=non_negative, doc="the bar's height, 8-bit grey levels"),
    "bar_profile": Value("vector", None, doc="the bar's template across the pin, grey levels 0.02 mm apart"),
    "bar_offset_mm": Value("number", 0.0, doc="where the bar sits beside the axis at the reference view"),
    "bar_reference_deg": Value("vector", None, length=5, doc="the view angles the bar model is taken at"),
    "bar_slopes_mm_per_deg": Value("vector", None, length=5, doc="how the bar's offset moves with those angles"),
})

# the per-view part of a pin: how the pin looks from that view and whether that view checks it
_PIN_LOOK_KEYS = ("index", "inspect", "visibility", "bar_polarity", "bar_width_mm", "bar_contrast", "bar_profile",
                  "bar_offset_mm", "bar_reference_deg", "bar_slopes_mm_per_deg")
VIEW = Section({
    "name": _TEXT,
    "camera_id": Value("str", "cam0", doc="which camera sees this view; views of one camera are presented one after the other"),
    "camera": CAMERA,
    "cam_T_g": _MATRIX4,
    "window": Value("vector", length=4, check=_window, doc="search window [u0, v0, u1, v1] in this view, px"),
    "guard_band_mm": Value("number", check=non_negative, doc="this view's guard band across its line of sight"),
    "pins": ListOf(Section({k: PIN.fields[k] for k in _PIN_LOOK_KEYS}), min_items=1),
    "setup": Value("any", None, doc="this view's set-up figures (for a person)"),
})


def _part_version(v) -> str | None:
    return None if 1 <= v <= MAX_PART_VERSION else f"must be 1..{MAX_PART_VERSION}, got {v}"


def _schema(v) -> str | None:
    return None if v in READABLE_SCHEMAS else f"this software reads {' or '.join(map(str, READABLE_SCHEMAS))}, got {v}"


# What commissioning learned and from what (``setup_tools.commission``).  Per pin, for the per-frame
# visibility check still to come: how often the cell's frames showed it and its straight scatter there.
COMMISSIONING = Section({
    "from_version": Value("int", doc="the bundle version commissioned"),
    "from_sha256": _TEXT,
    "created": Value("str", doc="ISO 8601 time of the commissioning"),
    "frames": Value("int", check=non_negative, doc="frames in the IMAGES folder"),
    "frames_used": Value("int", check=non_negative, doc="frames found and learned from"),
    "frame_sha256": ListOf(_TEXT, doc="sha256 of every frame file read, in name order"),
    "excluded": ListOf(Section({"frame": _TEXT, "reason": _TEXT}), default=[], doc="frames not learned from, and why"),
    "camera_turn_deg": Value("vector", [0.0, 0.0], length=2,
                             doc="(azimuth, elevation) the camera was found turned about the centre of its view, "
                                 "applied to inspection_pose.cam_T_g"),
    "pins": ListOf(Section({
        "index": Value("int", check=non_negative),
        "seen_share": Value("number", check=_unit_interval, doc="share of the used frames where the pin was observable"),
        "bias_mm": Value("number", doc="median signed tip deviation before, removed from the bar offset"),
        "straight_rms_mm": Value("number", check=non_negative, doc="RMS tip deviation of the straight pins after"),
        "straight_max_mm": Value("number", check=non_negative, doc="largest tip deviation of the straight pins after"),
    }), default=[]),
    "before": Value("any", None, doc="figures on the used frames with the bundle commissioned (for a person)"),
    "after": Value("any", None, doc="the same with this bundle"),
}, optional=True, none_if_absent=True)

MANIFEST = Section({
    "schema_version": Value("int", check=_schema),
    "part": Section({
        "id": Value("str", check=part_id_problem),
        "version": Value("int", check=_part_version,
                         doc="1..2**31-1: a register, a file name and a log line hold it"),
        "name": _TEXT,
    }),
    "created": Value("str", doc="ISO 8601 time of the build"),
    "tool_version": _TEXT,
    "cad": Section({"file": _TEXT, "sha256": _TEXT}, optional=True, none_if_absent=True),
    "camera": CAMERA,
    "inspection_pose": Section({
        "name": _TEXT,
        "camera_id": Value("str", "cam0", doc="which camera sees the first view"),
        "cam_T_g": _MATRIX4,
        "selection": Value("any", None, doc="the set-up's candidate table (for a person)"),
    }),
    "views": ListOf(VIEW, default=None, doc="the second and later views (None: one view)"),
    "grasp": Section({
        "g_T_obj": _MATRIX4,
        "gap_mm": Value("number", check=non_negative),
        "tcp_T_g": Value("matrix", None, length=4, check=_rigid, doc="TCP to grasp frame; None: the TCP axes are the grasp axes"),
    }),
    "search": Section({
        "dx_mm": Value("number", check=non_negative),
        "dy_mm": Value("number", check=non_negative),
        "dtheta_deg": Value("number", check=non_negative),
        "angle_step_deg": Value("number", check=positive),
        "coarse_level": Value("int", check=lambda v: None if v == COARSE_LEVEL
                              else f"this software searches at level {COARSE_LEVEL}, got {v}"),
        "min_score": Value("number", check=_unit_interval),
        "second_search_below": Value("number", None, check=_unit_interval,
                                     doc="a first search scoring below this is followed by the whole-pin search (None: the matcher's own)"),
        "window": Value("vector", length=4, check=_window, doc="search window [u0, v0, u1, v1], px"),
    }),
    "pins": ListOf(PIN, min_items=1),
    "body_outline": ListOf(ListOf(Value("vector", length=3), min_items=4), default=None,
                           doc="the body as convex pieces, each its points (object frame, mm): a pin station inside a "
                               "piece's projected hull at the measured pose is not measured (None: the fingers only)"),
    "inspection": Section({
        "method": Value("str", choices=("metric",)),
        "rule": _TEXT,
        "guard_band_mm": Value("number", check=non_negative),
        "guard_band_rule": _TEXT,
        "pin_reference": Value("str", "pose", choices=PIN_REFERENCES,
                               doc="pose: a pin's deviation from where the pose puts it; pins: from the other pins' common shift"),
        "setup": Value("any", None, doc="the set-up simulation's figures (for a person)"),
        "cutoffs": Section({
            "metric": Section({"accept_at_most_mm": Value("any", None, doc="per pin index: limit minus guard band (for a person)")},
                              optional=True),
            **{m: Section({"cutoff": Value("number", None, doc="a score below it would reject (None: the set-up found none)"),
                           "separated_at_setup": Value("bool", False), "margin": Value("number", None)}, optional=True)
               for m in METHODS},
        }, optional=True, none_if_absent=True, doc="cut-offs of the reported scores, per method (None: none)"),
        "vector_guard_band_mm": Value("number", None, check=non_negative,
                                      doc="several views: the guard band of the tip's deviation vector (circle rule)"),
        "max_tilt_deg": Value("number", None, check=positive,
                              doc="several views: a part tilted out of the grasp plane by more is rejected"),
    }),
    "commissioning": COMMISSIONING,
})


@dataclass(frozen=True)
class ArraySpec:
    """One array: its dtype kind ('f' float, 'i' signed, 'u' unsigned) and shape in symbols."""

    name: str
    kind: str
    shape: tuple
    doc: str


def search_rows_arrays(level: int, whole_pins: bool) -> tuple[str, str]:
    """(index, offsets) array names of the template rows a search at ``level`` uses: the pins near
    their base only, or (``whole_pins``) the whole pins."""
    stem = f"tmpl_level{level}{'_whole' if whole_pins else ''}"
    return f"{stem}_index", f"{stem}_offsets"


# T: templates (angles), N: model points over all templates, M: rows of one search selection,
# F: bytes of the packed finger mask (width x height bits)
_SYMBOL_NAMES = {"T": "templates", "N": "model points", "M": "rows in one search selection"}
ARRAYS = (
    ArraySpec("tmpl_angles_deg", "f", ("T",), "template angles about the closing axis, deg"),
    ArraySpec("tmpl_offsets", "i", ("T+1",), "per template: its first row in the point arrays"),
    ArraySpec("tmpl_points_obj", "f", ("N", 3), "model edge points, object frame, mm"),
    ArraySpec("tmpl_tangents_obj", "f", ("N", 3), "edge tangents, object frame"),
    ArraySpec("tmpl_far_points_obj", "f", ("N", 3), "far edge of a face seen edge-on (NaN: none), mm"),
    ArraySpec("tmpl_flip_normals_obj", "f", ("N", 3), "normal of that face, object frame"),
    ArraySpec("tmpl_labels", "i", ("N",), "0 body, k pin k"),
    ArraySpec("tmpl_refine", "u", ("N",), "1: the first fit uses the point (pins near their base)"),
    *(ArraySpec(name, "i", shape, f"level-{lv} search rows{' (whole pins)' if whole else ''}")
      for lv in SEARCH_LEVELS for whole in (False, True)
      for name, shape in zip(search_rows_arrays(lv, whole), (("M",), ("T+1",)))),
    ArraySpec("finger_mask_bits", "u", ("F",), "np.packbits of the (height, width) finger mask"),
)


def check_manifest(manifest, source: str) -> dict:
    """The validated manifest (defaults filled in); ``ConfigError`` naming ``source`` and the key.

    Beyond each key's type and range, what only makes sense together: a pin's allowed deviation is at
    most its hole clearance (a limit edited wider would pass bent pins), the search window lies in
    the image, the pins fit the PIN_OK bitmap, and every further view names the manifest's pins, once each.
    """
    m = validate(MANIFEST, manifest, source=source)
    pins = m["pins"]
    if len(pins) > MAX_PINS:
        raise ConfigError(f"{source}: pins: {len(pins)} pins, the PIN_OK bitmap holds at most {MAX_PINS}")
    for i, pin in enumerate(pins):
        clearance = (pin["hole_diameter_mm"] - pin["diameter_mm"]) / 2
        if clearance <= 0:
            raise ConfigError(f"{source}: pins[{i}].hole_diameter_mm: {pin['hole_diameter_mm']} mm does not clear "
                              f"the pin's {pin['diameter_mm']} mm")
        if pin["allowed_deviation_mm"] > clearance + 1e-9:
            raise ConfigError(f"{source}: pins[{i}].allowed_deviation_mm: {pin['allowed_deviation_mm']} mm is more than "
                              f"the hole clearance (hole - pin) / 2 = {clearance:g} mm")
    _check_window(m["camera"], m["search"]["window"], f"{source}: search.window")
    views = m["views"]
    if views is not None:
        if m["schema_version"] < 3:
            raise ConfigError(f"{source}: views: schema {m['schema_version']} bundles hold one view")
        if len(views) + 1 > MAX_VIEWS:
            raise ConfigError(f"{source}: views: {len(views) + 1} views, a bundle holds at most {MAX_VIEWS}")
        indices = sorted(p["index"] for p in pins)
        names = view_names(m)
        for k, v in enumerate(views):
            where = f"{source}: views[{k}]"
            if v["name"] in names[:k + 1]:
                raise ConfigError(f"{where}.name: view '{v['name']}' appears twice")
            _check_window(v["camera"], v["window"], f"{where}.window")
            if sorted(p["index"] for p in v["pins"]) != indices:
                raise ConfigError(f"{where}.pins: must list the manifest's pins {indices} once each")
    return m


def _check_window(cam: dict, window, where: str) -> None:
    u0, v0, u1, v1 = window
    if u1 > cam["width"] or v1 > cam["height"]:
        raise ConfigError(f"{where}: {[u0, v0, u1, v1]} reaches outside the {cam['width']}x{cam['height']} image")


def view_count(manifest: dict) -> int:
    """How many views a validated manifest holds (1 without ``views``)."""
    return 1 + len(manifest.get("views") or ())


def view_array_name(view: int, name: str) -> str:
    """The bundle's name of view ``view``'s array ``name`` (view 0 keeps the plain names)."""
    return name if view == 0 else f"view{view}_{name}"


def view_names(m: dict) -> list[str]:
    """The inspection poses' names of manifest ``m``, the first view's first."""
    return [m["inspection_pose"]["name"]] + [v["name"] for v in m.get("views") or ()]


def view_manifest(manifest: dict, view: int) -> dict:
    """View ``view`` of a validated manifest as a one-view manifest: what ``MatchModel`` and the pin
    check read (camera, pose, window, each pin's look, guard band); view 0 is the manifest itself."""
    if view == 0:
        return manifest
    v = manifest["views"][view - 1]
    looks = {p["index"]: p for p in v["pins"]}
    return {
        **manifest,
        "camera": v["camera"],
        "inspection_pose": {"name": v["name"], "camera_id": v["camera_id"], "cam_T_g": v["cam_T_g"], "selection": None},
        "search": {**manifest["search"], "window": v["window"]},
        "pins": [{**p, **looks[p["index"]]} for p in manifest["pins"]],
        "inspection": {**manifest["inspection"], "guard_band_mm": v["guard_band_mm"], "setup": v["setup"]},
        "views": None,
    }


def view_arrays(arrays: dict, view: int) -> dict:
    """View ``view``'s arrays under the plain names."""
    return {a.name: arrays[view_array_name(view, a.name)] for a in ARRAYS}


def _rows(a: np.ndarray) -> int:
    return a.shape[0] if a.ndim else -1  # -1: a 0-d array, which no shape check accepts


def check_arrays(arrays: dict, manifest: dict, source: str) -> str | None:
    """What is wrong with the arrays of a validated manifest (one line), or None: every view's arrays
    (``view_array_name``), nothing else."""
    views = view_count(manifest)
    declared = [view_array_name(k, a.name) for k in range(views) for a in ARRAYS]
    missing = [n for n in declared if n not in arrays]
    if missing:
        return f"{source}: missing array '{missing[0]}'" + (f" (and {len(missing) - 1} more)" if len(missing) > 1 else "")
    extra = sorted(set(arrays) - set(declared))
    if extra:
        return f"{source}: array '{extra[0]}' is not part of schema {manifest['schema_version']} with {views} view(s)"
    for k in range(views):
        problem = _check_view_arrays(view_arrays(arrays, k), view_manifest(manifest, k), source,
                                     "" if k == 0 else f"view{k}_")
        if problem:
            return problem
    return None


def _check_view_arrays(arrays: dict, manifest: dict, source: str, prefix: str) -> str | None:
    """One view's arrays (plain names) against its one-view manifest; names in messages get ``prefix``."""
    cam = manifest["camera"]
    sizes = {"T": _rows(arrays["tmpl_angles_deg"]), "N": _rows(arrays["tmpl_points_obj"]),
             "F": (cam["width"] * cam["height"] + 7) // 8}
    sizes["T+1"] = sizes["T"] + 1
    for spec in ARRAYS:
        a = arrays[spec.name]
        if a.dtype.kind != spec.kind:
            return f"{source}: array '{prefix}{spec.name}' has dtype {a.dtype}, expected kind '{spec.kind}' ({spec.doc})"
        want = tuple(sizes.get(d, d) for d in spec.shape)
        if len(a.shape) != len(want) or any(isinstance(w, int) and s != w for s, w in zip(a.shape, want)):
            return f"{source}: array '{prefix}{spec.name}' has shape {a.shape}, expected {spec.shape} = {want}"
    counts = {**sizes, "M": max(len(arrays[search_rows_arrays(lv, whole)[0]]) for lv in SEARCH_LEVELS for whole in (False, True))}
    for symbol, limit in SYMBOL_LIMITS.items():
        if counts[symbol] > limit:
            return f"{source}: {prefix}{counts[symbol]} {_SYMBOL_NAMES[symbol]}, more than the {limit} a bundle may hold"
    widest = int(np.diff(arrays["tmpl_offsets"]).max(initial=0))
    if widest > MAX_TEMPLATE_POINTS:
        return f"{source}: {prefix}a template of {widest} model points, more than the {MAX_TEMPLATE_POINTS} one may hold"
    if sizes["T"] < 1:
        return f"{source}: no templates ({prefix}tmpl_angles_deg is empty)"
    offsets = arrays["tmpl_offsets"]
    if offsets[0] != 0 or offsets[-1] != sizes["N"] or np.any(np.diff(offsets) < 0):
        return f"{source}: {prefix}tmpl_offsets must rise from 0 to the {sizes['N']} model points"
    labels = arrays["tmpl_labels"]
    pins = {p["index"] for p in manifest["pins"]}
    if not set(np.unique(labels).tolist()) <= pins | {0}:
        return f"{source}: {prefix}tmpl_labels name a pin the manifest does not list"
    for lv in SEARCH_LEVELS:
        for whole in (False, True):
            index_name, offsets_name = search_rows_arrays(lv, whole)
            index, offs = arrays[index_name], arrays[offsets_name]
            if offs[0] != 0 or offs[-1] != len(index) or np.any(np.diff(offs) < 0):
                return f"{source}: {prefix}{offsets_name} must rise from 0 to the {len(index)} rows of {prefix}{index_name}"
            if len(index) and (index.min() < 0 or index.max() >= sizes["N"]):
                return f"{source}: {prefix}{index_name} points outside the {sizes['N']} model points"
    for name in ("tmpl_angles_deg", "tmpl_points_obj", "tmpl_tangents_obj", "tmpl_flip_normals_obj"):
        if not np.all(np.isfinite(arrays[name])):
            return f"{source}: array '{prefix}{name}' holds NaN or infinite values"
    return None
