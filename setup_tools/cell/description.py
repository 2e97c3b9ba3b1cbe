"""The cell description (YAML): camera, gripper, lighting and materials, in-hand range and candidate inspection poses.

Example (every key optional; the defaults are the paper's cell)::

    camera: {width: 1920, height: 1080, fx: 1733, fy: 1733, cx: 959.5, cy: 539.5, dist: [0, 0, 0, 0, 0]}
    gripper: {finger_width_mm: 4, finger_thickness_mm: 4, finger_length_mm: 30, pad_height_mm: 5}
    lighting:
      mode: front                # or backlight
      background: 0.12           # default per mode (front 0.12, backlight 0.95)
      ambient: 0.05
      lights:                    # default per mode: coaxial + one from above the image
        - {off_axis_deg: 0, around_deg: 0, power: 0.55}
        - {off_axis_deg: 59.04, around_deg: 0, power: 0.35}
    materials:
      plastic: {albedo: 0.45, specular: 0.15, shininess: 12}
      metal: {albedo: 0.45, specular: 0.85, shininess: 40}    # leads, shells
      fingers: {albedo: 0.30, specular: 0.10, shininess: 8}
    in_hand_range: {dx_mm: 2.5, dy_mm: 2.5, dtheta_deg: 10}
    inspection_poses:
      - {name: front, view: {azimuth_deg: 0, elevation_deg: 0, distance_mm: 150}}
      - {name: calibrated, cam_T_g: [[1,0,0,0],[0,1,0,0],[0,0,1,150],[0,0,0,1]]}
      - {name: side, camera_id: cam1, view: {azimuth_deg: 90}}   # a second camera: seen at the same trigger
    robot: {tcp_T_g: [[1,0,0,0],[0,1,0,0],[0,0,1,120],[0,0,0,1]]}   # optional, for hand-eye calibration

For ``pinspect-setup calibrate hand-eye`` a pose may also carry the robot's
``base_T_tcp`` at that view; the calibration writes ``robot.base_T_cam`` and
each such pose's ``cam_T_g = inv(base_T_cam) @ base_T_tcp @ tcp_T_g``.
``camera.rms_px`` records the error of the intrinsics calibration.

A ``view`` places the camera on a sphere around the grasp origin: it starts on
the closing axis (g's -z side, looking along +z, image up = g's +y, i.e. away
from the pins), is raised by ``elevation_deg`` about g's x axis and turned by
``azimuth_deg`` about g's y axis.  ``cam_T_g`` gives a calibrated pose exactly.
Each pose is a view of one camera (``camera_id``, default ``cam0``): two views of
one camera are the robot presenting the part twice, views of two cameras (a second
OAK, the other sensor of a stereo OAK) see it at one trigger.  ``pinspect-setup
build --views 2`` picks the pair of poses that inspects the pins best.

Lights are distant and move with the camera: ``off_axis_deg`` from the optical
axis, tilted towards ``around_deg`` in the image (0 = up, 90 = right).  Left
out, lights and materials are the renderer's defaults (``render.Lighting``), so
a cell without them renders exactly as before they existed.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from service.core import transforms as T
from service.core.camera_model import DEFAULT_FOCAL_PX, DEFAULT_SIZE, CameraModel
from service.core.config_schema import ConfigError, ListOf, Section, Value, load, non_negative, positive, validate
from setup_tools.sim.render import MAX_LIGHTS, Light, Lighting, Material, Materials

DEFAULT_DISTANCE_MM = 150.0
# (name, azimuth_deg, elevation_deg): straight on, turned about the pin axis, and raised / lowered.
DEFAULT_VIEWS = (
    ("front", 0.0, 0.0),
    ("left30", -30.0, 0.0),
    ("right30", 30.0, 0.0),
    ("below20", 0.0, -20.0),
    ("above20", 0.0, 20.0),
    ("right60", 60.0, 0.0),
)

_W, _H = DEFAULT_SIZE


def _dist_check(v):
    return None if len(v) in (0, 4, 5, 8, 12, 14) else f"expected 0, 4, 5, 8, 12 or 14 coefficients, got {len(v)}"


CAMERA_SCHEMA = Section(
    {
        "width": Value("int", _W, "image width, px", check=positive),
        "height": Value("int", _H, "image height, px", check=positive),
        "fx": Value("number", DEFAULT_FOCAL_PX, "focal length, px", check=positive),
        "fy": Value("number", DEFAULT_FOCAL_PX, "focal length, px", check=positive),
        "cx": Value("number", (_W - 1) / 2, "principal point u, px"),
        "cy": Value("number", (_H - 1) / 2, "principal point v, px"),
        "dist": Value("vector", lambda: [0.0] * 5, "OpenCV distortion k1 k2 p1 p2 [k3 ...]", check=_dist_check),
        "rms_px": Value("number", None, "RMS reprojection error of the calibration that gave these values, px", check=non_negative),
    },
    optional=True,
)

GRIPPER_SCHEMA = Section(
    {
        "finger_width_mm": Value("number", 4.0, "finger width along the grasp x axis, mm", check=positive),
        "finger_thickness_mm": Value("number", 4.0, "finger thickness along the closing axis, mm", check=positive),
        "finger_length_mm": Value("number", 30.0, "finger length from its tip towards the palm, mm", check=positive),
        "pad_height_mm": Value("number", 5.0, "height of the contact pad; the grasp origin is its centre, mm", check=positive),
        "finger_cad": Value("str", None, "optional CAD file of one finger (its contact face in z = 0, body towards +z)"),
    },
    optional=True,
)

def _unit_interval(v):
    return None if 0 <= v <= 1 else f"must be in 0..1, got {v}"


def _off_axis(v):
    return None if 0 <= v <= 180 else f"must be in 0..180 deg, got {v}"


def _material_schema(m: Material) -> Section:
    return Section(
        {
            "albedo": Value("number", m.albedo, "diffuse reflectance, 0..1", check=_unit_interval),
            "specular": Value("number", m.specular, "specular strength (held-out model: Fresnel F0), >= 0", check=non_negative),
            "shininess": Value("number", m.shininess, "Blinn-Phong exponent (held-out model: GGX roughness sqrt(2/(n+2))), > 0",
                               check=positive),
        },
        optional=True,
    )


_DEFAULT_MATERIALS = Materials()

CELL_SCHEMA = Section(
    {
        "camera": CAMERA_SCHEMA,
        "gripper": GRIPPER_SCHEMA,
        "lighting": Section(
            {
                "mode": Value("str", "front", "front (panel behind the part, lit from the camera) or backlight",
                              choices=("front", "backlight")),
                "background": Value("number", None, "radiance of the background, 0..1 (default per mode)", check=non_negative),
                "ambient": Value("number", Lighting.ambient, "radiance without any light, share of the albedo", check=non_negative),
                "lights": ListOf(
                    Section(
                        {
                            "off_axis_deg": Value("number", 0.0, "angle from the camera's optical axis, deg", check=_off_axis),
                            "around_deg": Value("number", 0.0, "direction of that tilt in the image, 0 = up, 90 = right, deg"),
                            "power": Value("number", 0.5, "radiance scale", check=non_negative),
                        }
                    ),
                    default=None,
                    min_items=1,
                    doc="distant lights fixed to the camera (default per mode: coaxial + one from above)",
                ),
            },
            optional=True,
        ),
        "materials": Section(
            {
                "plastic": _material_schema(_DEFAULT_MATERIALS.plastic),
                "metal": _material_schema(_DEFAULT_MATERIALS.metal),
                "fingers": _material_schema(_DEFAULT_MATERIALS.fingers),
            },
            optional=True,
        ),
        "in_hand_range": Section(
            {
                "dx_mm": Value("number", 2.5, "in-hand slip range +-, grasp x, mm", check=non_negative),
                "dy_mm": Value("number", 2.5, "in-hand slip range +-, grasp y, mm", check=non_negative),
                "dtheta_deg": Value("number", 10.0, "in-hand turn range +- about the closing axis, deg", check=non_negative),
            },
            optional=True,
        ),
        "robot": Section(
            {
                "tcp_T_g": Value("matrix", None, "grasp frame on the robot tool (from the gripper's drawing), 4x4, mm", length=4),
                "base_T_cam": Value("matrix", None, "camera pose in the robot base (hand-eye calibration), 4x4, mm", length=4),
            },
            optional=True,
        ),
        "inspection_poses": ListOf(
            Section(
                {
                    "name": Value("str"),
                    "camera_id": Value("str", "cam0", "which camera sees this view: views of one camera are presented "
                                                      "one after the other, views of different cameras at one trigger"),
                    "cam_T_g": Value("matrix", None, "calibrated camera pose, 4x4, mm", length=4),
                    "base_T_tcp": Value("matrix", None, "robot tool pose at this inspection pose, 4x4, mm", length=4),
                    "view": Section(
                        {
                            "azimuth_deg": Value("number", 0.0),
                            "elevation_deg": Value("number", 0.0),
                            "distance_mm": Value("number", DEFAULT_DISTANCE_MM, check=positive),
                        },
                        optional=True,
                        none_if_absent=True,
                    ),
                }
            ),
            default=None,
            min_items=1,
        ),
    }
)


@dataclass(frozen=True)
class GripperSpec:
    """Parametric parallel fingers (or one finger's CAD file), mm."""

    finger_width_mm: float = 4.0
    finger_thickness_mm: float = 4.0
    finger_length_mm: float = 30.0
    pad_height_mm: float = 5.0
    finger_cad: Path | None = None


@dataclass(frozen=True)
class InspectionPose:
    name: str
    cam_T_g: np.ndarray
    base_T_tcp: np.ndarray | None = None  # where the robot holds the tool for this view (hand-eye calibration)
    camera_id: str = "cam0"  # which camera sees this view (several: seen at one trigger)


@dataclass(frozen=True)
class InHandRange:
    """Half-widths of the in-hand slip (+- each), mm and degrees."""

    dx_mm: float = 2.5
    dy_mm: float = 2.5
    dtheta_deg: float = 10.0


@dataclass(frozen=True)
class Cell:
    camera: CameraModel
    gripper: GripperSpec
    lighting: Lighting
    in_hand_range: InHandRange
    inspection_poses: tuple[InspectionPose, ...]
    source: str = "defaults"
    raw: dict = field(default_factory=dict, repr=False, compare=False)
    tcp_T_g: np.ndarray | None = None  # robot.tcp_T_g
    base_T_cam: np.ndarray | None = None  # robot.base_T_cam

    def pose(self, name: str | None) -> InspectionPose:
        """The named inspection pose (the first one when ``name`` is None)."""
        if name is None:
            return self.inspection_poses[0]
        for p in self.inspection_poses:
            if p.name == name:
                return p
        known = ", ".join(p.name for p in self.inspection_poses)
        raise ConfigError(f"{self.source}: inspection_poses: no pose named '{name}' (known: {known})")


def view_pose(azimuth_deg: float, elevation_deg: float, distance_mm: float = DEFAULT_DISTANCE_MM) -> np.ndarray:
    """``cam_T_g`` of a camera on a sphere around the grasp origin (see the module docstring)."""
    g_R_view = T.rot_y(np.radians(azimuth_deg)) @ T.rot_x(np.radians(elevation_deg))
    eye = T.apply(g_R_view, [[0.0, 0.0, -distance_mm]])[0]
    up = T.rotate_vectors(g_R_view, [[0.0, 1.0, 0.0]])[0]
    return T.look_at(eye, (0.0, 0.0, 0.0), up)


def default_cell() -> Cell:
    return cell_from_dict(validate(CELL_SCHEMA, {}, source="defaults"), source="defaults")


def load_cell(path: str | Path | None) -> Cell:
    """Read and validate a cell file; ``None`` gives the default (paper-like) cell."""
    if path is None:
        return default_cell()
    return cell_from_dict(load(path, CELL_SCHEMA), source=str(path))


def cell_from_dict(d: dict, *, source: str) -> Cell:
    """Build a Cell from a validated mapping (see ``CELL_SCHEMA``)."""
    camera = CameraModel.from_dict(d["camera"])
    g = d["gripper"]
    finger_cad = None
    if g["finger_cad"] is not None:
        finger_cad = Path(g["finger_cad"])
        if not finger_cad.is_absolute() and source != "defaults":
            finger_cad = Path(source).parent / finger_cad
    gripper = GripperSpec(
        finger_width_mm=g["finger_width_mm"],
        finger_thickness_mm=g["finger_thickness_mm"],
        finger_length_mm=g["finger_length_mm"],
        pad_height_mm=g["pad_height_mm"],
        finger_cad=finger_cad,
    )
    lighting = _lighting(d["lighting"], d["materials"], source)
    r = d["in_hand_range"]
    in_hand = InHandRange(dx_mm=r["dx_mm"], dy_mm=r["dy_mm"], dtheta_deg=r["dtheta_deg"])
    poses = []
    if d["inspection_poses"] is None:
        poses = [InspectionPose(n, view_pose(az, el)) for n, az, el in DEFAULT_VIEWS]
    else:
        names = set()
        for i, p in enumerate(d["inspection_poses"]):
            where = f"{source}: inspection_poses[{i}]"
            if p["name"] in names:
                raise ConfigError(f"{where}.name: duplicate pose name '{p['name']}'")
            names.add(p["name"])
            if (p["cam_T_g"] is None) == (p["view"] is None):
                raise ConfigError(f"{where}: give exactly one of cam_T_g or view")
            base_T_tcp = _rigid(p["base_T_tcp"], f"{where}.base_T_tcp")
            if p["cam_T_g"] is not None:
                poses.append(InspectionPose(p["name"], _rigid(p["cam_T_g"], f"{where}.cam_T_g"), base_T_tcp, p["camera_id"]))
            else:
                v = p["view"]
                poses.append(InspectionPose(p["name"], view_pose(v["azimuth_deg"], v["elevation_deg"], v["distance_mm"]),
                                            base_T_tcp, p["camera_id"]))
    robot = d["robot"]
    return Cell(
        camera, gripper, lighting, in_hand, tuple(poses), source=source, raw=d,
        tcp_T_g=_rigid(robot["tcp_T_g"], f"{source}: robot.tcp_T_g"),
        base_T_cam=_rigid(robot["base_T_cam"], f"{source}: robot.base_T_cam"),
    )


def _lighting(lit: dict, materials: dict, source: str) -> Lighting:
    """The validated ``lighting`` and ``materials`` sections as the renderer's Lighting."""
    lights = None
    if lit["lights"] is not None:
        if len(lit["lights"]) > MAX_LIGHTS:
            raise ConfigError(f"{source}: lighting.lights: at most {MAX_LIGHTS} lights, got {len(lit['lights'])}")
        lights = tuple(Light(x["off_axis_deg"], x["around_deg"], x["power"]) for x in lit["lights"])
    mats = Materials(**{k: Material(**v) for k, v in materials.items()})
    return Lighting(mode=lit["mode"], background=lit["background"], lights=lights, ambient=lit["ambient"], materials=mats)


def _rigid(m, where: str) -> np.ndarray | None:
    """A validated 4x4 list (or None) as float64, refused unless it is a rigid transform."""
    if m is None:
        return None
    m = np.asarray(m, dtype=np.float64)
    if not T.is_rigid(m, atol=1e-4):
        raise ConfigError(f"{where}: not a rigid transform (rotation must be orthonormal, last row 0 0 0 1)")
    return m
