"""Offscreen rasteriser of the simulated cell: moderngl on EGL (Mesa llvmpipe on a CPU).

One pass writes three images: radiance (grey, linear, before the sensor model),
camera-frame depth in mm, and a per-pixel face id, so pin / body / finger masks
and per-pin visibility come from the same pass as the picture.  The projection
is the camera model's pinhole (OpenCV pixel centres); lens distortion is applied
afterwards by remapping the pinhole images, so rendered pixels obey exactly the
model that ``CameraModel.project`` and the device use.

Appearance (``Lighting``): distant lights in the camera frame, a background
level and one ``Material`` per material code (plastic, metal, fingers).  Two
shading models: ``phong`` (Lambert + Blinn-Phong point lights: the model every
set-up step renders with) and ``heldout`` (Oren-Nayar diffuse, a GGX /
Cook-Torrance lobe with Schlick Fresnel, each light a soft ring), which only
test sets use, so that a matcher or pin check is scored on shading its set-up
never saw.  Lighting modes: ``front`` (a matte panel behind the part, lit from
the camera side) and ``backlight`` (a bright diffuser behind the part: dark
silhouettes).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import cv2
import numpy as np

from service.core.camera_model import CameraModel
from setup_tools.cad.mesh import FINGER, METAL, PartMesh

BACKGROUND_ID = -1

MAX_LIGHTS = 4
SHADING_MODELS = ("phong", "heldout")

_VERTEX_SHADER = """
#version 410
uniform mat4 cam_T_obj;
uniform vec4 intrinsics;   // fx, fy, cx, cy (OpenCV pixels)
uniform vec2 canvas;       // width, height in pixels
uniform vec2 origin;       // pixel (u, v) of the canvas' top-left pixel centre
uniform vec2 depth_range;  // near, far in mm
in vec3 in_pos;
in vec3 in_normal;
out vec3 v_pos;
out vec3 v_normal;
void main() {
    vec4 p = cam_T_obj * vec4(in_pos, 1.0);
    v_pos = p.xyz;
    v_normal = mat3(cam_T_obj) * in_normal;
    float z = p.z;
    // OpenCV pixel u (centre of pixel i at u = i) -> GL window x = u - origin + 0.5
    float xw = intrinsics.x * p.x + (intrinsics.z - origin.x + 0.5) * z;
    float yw = intrinsics.y * p.y + (intrinsics.w - origin.y + 0.5) * z;
    float n = depth_range.x;
    float f = depth_range.y;
    gl_Position = vec4(2.0 * xw / canvas.x - z, 2.0 * yw / canvas.y - z,
                       (f + n) / (f - n) * z - 2.0 * f * n / (f - n), z);
}
"""

# compiled once per shading model (MODEL 0: Lambert + Blinn-Phong, 1: held-out Oren-Nayar + GGX with ring
# lights) and once unshaded (MODEL -1) for the id / depth pass: llvmpipe runs every branch a shader holds, so a
# program with one model shades twice as fast, and a pass that keeps only ids and depth needs no light at all
_FRAGMENT_SHADER = """
uniform vec3 material;      // albedo, specular, shininess
uniform int id_offset;
uniform int light_count;
uniform vec3 light_dirs[4]; // unit vectors towards the lights, camera frame
uniform float light_power[4];
uniform float ambient;
in vec3 v_pos;
in vec3 v_normal;
layout(location = 0) out float f_gray;
layout(location = 1) out int f_id;
layout(location = 2) out float f_depth;

const float PI = 3.14159265;
const int RING = 8;                 // samples on each held-out ring light
const float RING_RADIUS = 0.17;     // ring radius, rad (~10 deg)
const float DIFFUSE_SIGMA = 0.35;   // Oren-Nayar roughness, rad
const float LOBE_SCALE = 0.25;      // GGX lobe energy as a share of a mirror's: tin-plated leads are rough, and
                                    // a full-strength lobe floods every face that fronts the coaxial light

float oren_nayar(vec3 n, vec3 view, vec3 l) {
    float nl = dot(n, l);
    if (nl <= 0.0) return 0.0;
    float nv = max(dot(n, view), 1e-3);
    float s2 = DIFFUSE_SIGMA * DIFFUSE_SIGMA;
    float a = 1.0 - 0.5 * s2 / (s2 + 0.33);
    float b = 0.45 * s2 / (s2 + 0.09);
    vec3 vp = view - n * nv;
    vec3 lp = l - n * nl;
    float cos_phi = dot(vp, vp) * dot(lp, lp) > 1e-12 ? max(dot(normalize(vp), normalize(lp)), 0.0) : 0.0;
    float ti = acos(clamp(nl, 0.0, 1.0));
    float to = acos(clamp(nv, 0.0, 1.0));
    return material.x * nl * (a + b * cos_phi * sin(max(ti, to)) * tan(min(ti, to)));
}

float ggx(vec3 n, vec3 view, vec3 l) {
    float nl = dot(n, l);
    if (nl <= 0.0) return 0.0;
    float nv = max(dot(n, view), 1e-3);
    float alpha = sqrt(2.0 / (material.z + 2.0));   // the Blinn-Phong exponent as a GGX roughness
    float a2 = alpha * alpha;
    vec3 h = normalize(l + view);
    float nh = max(dot(n, h), 0.0);
    float q = nh * nh * (a2 - 1.0) + 1.0;
    float d = a2 / (PI * q * q);
    float k = alpha / 2.0;
    float g = nl / (nl * (1.0 - k) + k) * nv / (nv * (1.0 - k) + k);
    float f0 = clamp(material.y, 0.0, 1.0);
    float fresnel = f0 + (1.0 - f0) * pow(clamp(1.0 - dot(view, h), 0.0, 1.0), 5.0);  // clamp: pow of < 0 is NaN
    return LOBE_SCALE * PI * d * g * fresnel / (4.0 * nv);
}

void main() {
    f_id = id_offset + gl_PrimitiveID + 1;
    f_depth = v_pos.z;
#if MODEL < 0
    f_gray = 0.0;
#else
    vec3 view = normalize(-v_pos);
    vec3 n = dot(v_normal, v_normal) > 1e-12 ? normalize(v_normal) : normalize(cross(dFdx(v_pos), dFdy(v_pos)));
    n = faceforward(n, -view, n);
    float g = ambient * material.x;
    for (int i = 0; i < light_count; ++i) {
        vec3 l = light_dirs[i];
#if MODEL == 0
        {
            float diffuse = max(dot(n, l), 0.0);
            vec3 h = normalize(l + view);
            float spec = diffuse > 0.0 ? pow(max(dot(n, h), 0.0), material.z) : 0.0;
            g += light_power[i] * (material.x * diffuse + material.y * spec);
        }
#else
        {
            vec3 e1 = normalize(abs(l.x) < 0.9 ? cross(l, vec3(1.0, 0.0, 0.0)) : cross(l, vec3(0.0, 1.0, 0.0)));
            vec3 e2 = cross(l, e1);
            float spec = 0.0;  // the ring matters for highlights; diffuse light from a small ring is the centre's
            for (int j = 0; j < RING; ++j) {
                float phi = 2.0 * PI * float(j) / float(RING);
                spec += ggx(n, view, normalize(l + tan(RING_RADIUS) * (cos(phi) * e1 + sin(phi) * e2)));
            }
            g += light_power[i] * (oren_nayar(n, view, l) + spec / float(RING));
        }
#endif
    }
    f_gray = g;
#endif
}
"""


def _fragment_shader(model: int) -> str:
    """The fragment shader of shading model ``model`` (an index into SHADING_MODELS; -1: ids and depth only)."""
    return f"#version 410\n#define MODEL {model}\n{_FRAGMENT_SHADER}"


@dataclass(frozen=True)
class Material:
    """How one material answers light: diffuse ``albedo`` (0..1), ``specular`` strength (>= 0) and
    ``shininess`` (the Blinn-Phong exponent, > 0; the held-out model reads it as a GGX roughness)."""

    albedo: float
    specular: float
    shininess: float

    def to_dict(self) -> dict:
        return {k: float(v) for k, v in asdict(self).items()}


@dataclass(frozen=True)
class Materials:
    """One Material per material code; the defaults are the look every figure so far was made with."""

    plastic: Material = Material(0.45, 0.15, 12.0)
    metal: Material = Material(0.45, 0.85, 40.0)
    fingers: Material = Material(0.30, 0.10, 8.0)  # anodised aluminium: darker than the part, brighter than the panel

    def of(self, code: int) -> Material:
        """The material for a mesh's material code (unknown codes render as plastic)."""
        return {METAL: self.metal, FINGER: self.fingers}.get(code, self.plastic)

    def to_dict(self) -> dict:
        return {k: m.to_dict() for k, m in (("plastic", self.plastic), ("metal", self.metal), ("fingers", self.fingers))}


@dataclass(frozen=True)
class Light:
    """A distant light, fixed to the camera: ``off_axis_deg`` from the optical axis (0: at the camera),
    tilted towards ``around_deg`` in the image (0 = image up, 90 = image right); ``power`` scales its radiance."""

    off_axis_deg: float
    around_deg: float
    power: float

    def direction(self) -> tuple[float, float, float]:
        """Unit vector from the scene towards the light, camera frame."""
        t, a = np.radians(self.off_axis_deg), np.radians(self.around_deg)
        return (float(np.sin(t) * np.sin(a)), float(-np.sin(t) * np.cos(a)), float(-np.cos(t)))

    def to_dict(self) -> dict:
        return {k: float(v) for k, v in asdict(self).items()}


# coaxial light + a light from above the image (the direction (0, -1, -0.6)); a backlit part only gets stray light
_ABOVE_DEG = float(np.degrees(np.arctan2(1.0, 0.6)))
_MODE_LIGHTS = {
    "front": (Light(0.0, 0.0, 0.55), Light(_ABOVE_DEG, 0.0, 0.35)),
    "backlight": (Light(0.0, 0.0, 0.08), Light(_ABOVE_DEG, 0.0, 0.05)),
}


@dataclass(frozen=True)
class Lighting:
    """Everything about a frame's look that is not geometry.

    ``mode``: 'front' or 'backlight'; ``background``: radiance of the panel behind the part
    (None: per mode); ``lights``: up to MAX_LIGHTS lights (None: the mode's two); ``ambient``:
    share of each material's albedo seen without any light; ``materials``: per material code;
    ``model``: the shading, 'phong' (set-up) or 'heldout' (test sets only).
    """

    mode: str = "front"
    background: float | None = None
    lights: tuple[Light, ...] | None = None
    ambient: float = 0.05
    materials: Materials = field(default_factory=Materials)
    model: str = "phong"

    def __post_init__(self):
        if self.mode not in _MODE_LIGHTS:
            raise ValueError(f"lighting mode must be 'front' or 'backlight', got {self.mode!r}")
        if self.model not in SHADING_MODELS:
            raise ValueError(f"shading model must be one of {', '.join(SHADING_MODELS)}, got {self.model!r}")
        if self.lights is not None and not 1 <= len(self.lights) <= MAX_LIGHTS:
            raise ValueError(f"expected 1 to {MAX_LIGHTS} lights, got {len(self.lights)}")

    @property
    def background_radiance(self) -> float:
        if self.background is not None:
            return float(self.background)
        return 0.12 if self.mode == "front" else 0.95

    @property
    def active_lights(self) -> tuple[Light, ...]:
        return self.lights if self.lights is not None else _MODE_LIGHTS[self.mode]

    def to_dict(self) -> dict:
        """The resolved appearance (defaults filled in), for truth files."""
        return {
            "model": self.model,
            "mode": self.mode,
            "background": self.background_radiance,
            "ambient": float(self.ambient),
            "lights": [light.to_dict() for light in self.active_lights],
            "materials": self.materials.to_dict(),
        }


@dataclass(frozen=True)
class RenderItem:
    """A mesh placed in the camera frame by ``cam_T_obj`` (4x4, mm)."""

    mesh: PartMesh
    cam_T_obj: np.ndarray


@dataclass(frozen=True)
class RenderResult:
    """Images of one frame, (H, W) each, rows = v, columns = u.

    gray : float32 linear radiance (background included), anti-aliased; None where the render was asked
        for ids and depth only
    depth_mm : float32 camera-frame z of the visible surface, 0 on background
    face_id : int32 index into the concatenated faces of the rendered items, -1 on background
    face_offsets : (len(items) + 1,) start of each item's faces in ``face_id``
    content : (rows, cols) slices of the rectangle that was rendered; outside it every pixel is
        background (radiance = the background constant), which lets later stages skip it
    """

    gray: np.ndarray | None
    depth_mm: np.ndarray
    face_id: np.ndarray
    face_offsets: np.ndarray
    content: tuple = (slice(None), slice(None))

    def label_image(self, item: int, face_labels: np.ndarray) -> np.ndarray:
        """(H, W) int32 face label of ``item`` (BODY / pin index), -2 where the item is not visible."""
        lo, hi = self.face_offsets[item], self.face_offsets[item + 1]
        ids = self.face_id[self.content]
        mask = (ids >= lo) & (ids < hi)
        out = np.full(self.face_id.shape, -2, dtype=np.int32)
        window = out[self.content]
        window[mask] = face_labels[ids[mask] - lo]
        return out


class Renderer:
    """Renders PartMesh items for one camera model; reuse it across frames (context set-up ~0.3 s)."""

    def __init__(self, camera: CameraModel, *, samples: int = 4, jitter: int = 4, near_mm: float = 10.0,
                 far_mm: float = 2000.0):
        """``samples``: MSAA samples per pass; ``jitter``: sub-pixel shifted passes averaged for the grey
        image.  The 4x MSAA pattern already sits on quarter pixels, so the jitters step by
        1/(4 * jitter) px on a rotated grid: 4 passes place samples on 16 distinct columns and rows,
        and an edge is rendered to ~1/16 px, as a real sensor integrates it."""
        import moderngl

        k = np.arange(jitter)
        step = 1.0 / (4 * jitter)
        self._jitter = [(float((i - (jitter - 1) / 2) * step), float((((i * 3) % jitter) - (jitter - 1) / 2) * step)) for i in k]
        self.camera = camera
        self._near_far = (near_mm, far_mm)
        self._canvas_origin, canvas = _pinhole_canvas(camera)
        self._canvas = canvas
        try:
            self._ctx = moderngl.create_standalone_context(backend="egl")
        except Exception as e:  # the EGL driver stack is missing: say which packages provide it
            raise RuntimeError(
                f"cannot create an EGL OpenGL context ({e}); install Debian packages "
                "libegl1 libgl1 libegl-mesa0 libgl1-mesa-dri"
            ) from None
        ctx = self._ctx
        # one program per shading model, and the unshaded one (key -1) for the id / depth pass
        self._progs = {m: ctx.program(vertex_shader=_VERTEX_SHADER, fragment_shader=_fragment_shader(m))
                       for m in (-1, *range(len(SHADING_MODELS)))}
        self._samples = min(samples, ctx.max_samples)
        self._targets: dict[tuple[int, int], _Targets] = {}
        self._vaos: dict[int, tuple] = {}
        self._distortion_maps = _distortion_maps(camera, self._canvas_origin) if camera.has_distortion else None
        self._distorted_rects: dict[tuple, tuple[slice, slice]] = {}

    def close(self) -> None:
        self._ctx.release()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _vao(self, mesh: PartMesh):
        key = id(mesh)
        hit = self._vaos.get(key)
        if hit is not None and hit[0] is mesh:
            return hit
        if len(self._vaos) > 16:  # bent variants come and go; keep the cache small
            for _, vbo, ibo, vaos, _ in self._vaos.values():
                [vao.release() for vao in vaos.values()], vbo.release(), ibo.release()
            self._vaos.clear()
        normals = mesh.vertex_normals
        if normals is None:
            normals = np.zeros_like(mesh.vertices_mm)  # zero normal -> flat shading in the shader
        # Draw calls are grouped per material: sort faces and keep the permutation for face ids.
        order = np.argsort(mesh.face_materials, kind="stable")
        vbo = self._ctx.buffer(np.hstack([mesh.vertices_mm, normals]).astype("f4").tobytes())
        ibo = self._ctx.buffer(mesh.faces[order].astype("i4").tobytes())
        # the unshaded program has no normals: skip_errors lets its vertex array leave them out
        vaos = {m: self._ctx.vertex_array(prog, [(vbo, "3f 3f", "in_pos", "in_normal")], index_buffer=ibo, skip_errors=True)
                for m, prog in self._progs.items()}
        mats = mesh.face_materials[order]
        runs = []
        for m in np.unique(mats):
            idx = np.flatnonzero(mats == m)
            runs.append((int(m), int(idx[0]), int(idx[-1] + 1)))
        entry = (mesh, vbo, ibo, vaos, (order, runs))
        self._vaos[key] = entry
        return entry

    def render(self, items: list[RenderItem], *, lighting: Lighting = Lighting(), gray: bool = True) -> RenderResult:
        """Render ``items`` (all in one depth buffer) and return the frame's images; ``gray`` False leaves
        out the grey image (its jittered multisampled passes are most of a frame's cost), for callers
        that need only ids and depth."""
        # GL calls go to the current context, which is the last one created: with two renderers
        # alive, the older one would draw into the newer one's buffers
        with self._ctx:
            return self._render(items, lighting, gray)

    def _render(self, items: list[RenderItem], lighting: Lighting, with_gray: bool) -> RenderResult:
        ctx = self._ctx
        roi = self._roi(items)
        targets = self._targets_for(roi[2], roi[3])
        origin = (self._canvas_origin[0] + roi[0], self._canvas_origin[1] + roi[1])
        K = self.camera.K
        for prog in self._progs.values():
            prog["intrinsics"].value = (K[0, 0], K[1, 1], K[0, 2], K[1, 2])
            prog["depth_range"].value = self._near_far
            prog["canvas"].value = (targets.size[0], targets.size[1])
        model = SHADING_MODELS.index(lighting.model)
        shaded = self._progs[model]
        lights = lighting.active_lights
        pad = MAX_LIGHTS - len(lights)
        shaded["light_count"].value = len(lights)
        shaded["light_dirs"].value = [light.direction() for light in lights] + [(0.0, 0.0, -1.0)] * pad
        shaded["light_power"].value = [float(light.power) for light in lights] + [0.0] * pad
        shaded["ambient"].value = lighting.ambient
        ctx.enable(ctx.DEPTH_TEST)
        ctx.disable(ctx.CULL_FACE)

        offsets = [0]
        permutations = []
        for item in items:
            permutations.append(self._vao(item.mesh)[4][0])
            offsets.append(offsets[-1] + len(item.mesh.faces))

        def draw(fbo, m):
            prog = self._progs[m]
            fbo.use()
            for item, offset in zip(items, offsets):
                _, _, _, vaos, (_, runs) = self._vao(item.mesh)
                prog["cam_T_obj"].write(np.asarray(item.cam_T_obj, dtype="f4").T.tobytes())
                for material, start, stop in runs:
                    if m >= 0:
                        look = lighting.materials.of(material)
                        prog["material"].value = (look.albedo, look.specular, look.shininess)
                    prog["id_offset"].value = offset + start
                    vaos[m].render(vertices=3 * (stop - start), first=3 * start)

        # grey: multisampled passes at sub-pixel jitters, averaged (a finer edge than 4 samples give)
        gray_roi = None
        for ju, jv in self._jitter if with_gray else ():
            shaded["origin"].value = (origin[0] + ju, origin[1] + jv)
            targets.clear_gray(lighting.background_radiance)
            draw(targets.passes[0], model)
            g = targets.read_gray(ctx)
            gray_roi = g.copy() if gray_roi is None else gray_roi + g
        if gray_roi is not None:
            gray_roi *= np.float32(1.0 / len(self._jitter))
        # ids and depth: one unshaded pass, the face under each pixel centre
        self._progs[-1]["origin"].value = origin
        targets.clear_ids()
        draw(targets.passes[1], -1)
        ids_roi, depth_roi = targets.read_ids_depth()
        gray, ids, depth, content = self._compose(roi, gray_roi, ids_roi, depth_roi, lighting.background_radiance)

        # GL drew faces sorted by material; map the drawn index back to the mesh's own face index.
        face_id = ids
        face_id -= 1
        if any(len(p) and not np.array_equal(p, np.arange(len(p))) for p in permutations):
            lookup = np.concatenate([p + o for p, o in zip(permutations, offsets[:-1])]).astype(np.int32)
            window = face_id[content]
            fg = window >= 0
            window[fg] = lookup[window[fg]]
        return RenderResult(gray=gray, depth_mm=depth, face_id=face_id, face_offsets=np.asarray(offsets), content=content)

    def _roi(self, items: list[RenderItem]) -> tuple[int, int, int, int]:
        """Canvas rectangle (u0, v0, w, h) holding every item: the projected hull of each mesh's box."""
        cw, ch = self._canvas
        K = self.camera.K
        lo = np.array([np.inf, np.inf])
        hi = -lo
        for item in items:
            b = item.mesh.bounds_mm()
            corners = np.array([[b[i, 0], b[j, 1], b[k, 2]] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
            p = corners @ np.asarray(item.cam_T_obj)[:3, :3].T + np.asarray(item.cam_T_obj)[:3, 3]
            if np.any(p[:, 2] <= self._near_far[0]):
                return 0, 0, cw, ch
            uv = p[:, :2] / p[:, 2:3] * (K[0, 0], K[1, 1]) + (K[0, 2], K[1, 2]) - self._canvas_origin
            lo, hi = np.minimum(lo, uv.min(axis=0)), np.maximum(hi, uv.max(axis=0))
        if not np.all(np.isfinite(lo)):
            return 0, 0, _ROI_STEP, _ROI_STEP
        lo = np.clip(np.floor(lo) - 4, 0, (cw - 1, ch - 1)).astype(int)
        hi = np.clip(np.ceil(hi) + 4, 0, (cw - 1, ch - 1)).astype(int)
        # sizes in steps of _ROI_STEP so that frames of one part reuse the same buffers
        w = min(cw, -(-(hi[0] - lo[0] + 1) // _ROI_STEP) * _ROI_STEP)
        h = min(ch, -(-(hi[1] - lo[1] + 1) // _ROI_STEP) * _ROI_STEP)
        return int(min(lo[0], cw - w)), int(min(lo[1], ch - h)), int(w), int(h)

    def _targets_for(self, w: int, h: int) -> "_Targets":
        t = self._targets.get((w, h))
        if t is None:
            if len(self._targets) > 8:
                for old in self._targets.values():
                    old.release()
                self._targets.clear()
            t = self._targets[(w, h)] = _Targets(self._ctx, (w, h), self._samples)
        return t

    def _compose(self, roi, gray_roi, ids_roi, depth_roi, background: float):
        """Full-size images from the rendered canvas rectangle, lens distortion applied."""
        H, W = self.camera.height, self.camera.width
        gray = None if gray_roi is None else np.full((H, W), background, dtype=np.float32)
        ids = np.zeros((H, W), dtype=np.int32)
        depth = np.zeros((H, W), dtype=np.float32)
        u0, v0, w, h = roi
        if self._distortion_maps is None:
            sl = np.s_[v0 : v0 + h, u0 : u0 + w]
            ids[sl], depth[sl] = ids_roi, depth_roi
            if gray is not None:
                gray[sl] = gray_roi
            return gray, ids, depth, sl
        sl = self._distorted_rects.get(roi)
        if sl is None:
            sl = self._distorted_rects[roi] = self._distorted_rect(roi)
        if sl[0].stop <= sl[0].start:
            return gray, ids, depth, sl
        mx, my = self._distortion_maps
        sx, sy = mx[sl] - np.float32(u0), my[sl] - np.float32(v0)
        if gray is not None:
            gray[sl] = cv2.remap(gray_roi, sx, sy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=background)
        ids[sl] = cv2.remap(ids_roi.astype(np.float32), sx, sy, cv2.INTER_NEAREST).astype(np.int32)
        depth[sl] = cv2.remap(depth_roi, sx, sy, cv2.INTER_NEAREST)
        return gray, ids, depth, sl

    def _distorted_rect(self, roi) -> tuple[slice, slice]:
        """The output-image rectangle whose pixels sample the canvas rectangle ``roi``."""
        u0, v0, w, h = roi
        mx, my = self._distortion_maps
        inside = (mx >= u0) & (mx <= u0 + w - 1) & (my >= v0) & (my <= v0 + h - 1)
        rows = np.flatnonzero(inside.any(axis=1))
        cols = np.flatnonzero(inside.any(axis=0))
        if rows.size == 0:
            return np.s_[0:0, 0:0]
        return np.s_[rows[0] : rows[-1] + 1, cols[0] : cols[-1] + 1]


_ROI_STEP = 64


class _Targets:
    """Draw buffers of one size: a multisampled grey image (anti-aliased edges) and a
    single-sample pass for ids and depth, so that a pixel's id is the face under its centre."""

    def __init__(self, ctx, size: tuple[int, int], samples: int):
        self.size = size
        ms_gray = ctx.renderbuffer(size, components=1, dtype="f4", samples=samples)
        ms_depth = ctx.depth_renderbuffer(size, samples=samples)
        gray = ctx.renderbuffer(size, components=1, dtype="f4")
        ids = ctx.renderbuffer(size, components=1, dtype="i4")
        depth = ctx.renderbuffer(size, components=1, dtype="f4")
        ss_gray = ctx.renderbuffer(size, components=1, dtype="f4")
        ss_depth = ctx.depth_renderbuffer(size)
        self.passes = (
            ctx.framebuffer(color_attachments=[ms_gray], depth_attachment=ms_depth),
            ctx.framebuffer(color_attachments=[ss_gray, ids, depth], depth_attachment=ss_depth),
        )
        self._gray = ctx.framebuffer(color_attachments=[gray])
        self._ids = ctx.framebuffer(color_attachments=[ids])
        self._depth = ctx.framebuffer(color_attachments=[depth])
        self._resources = [ms_gray, ms_depth, gray, ids, depth, ss_gray, ss_depth]

    def clear_gray(self, background: float) -> None:
        self.passes[0].clear(background, 0.0, 0.0, 0.0, depth=1.0)

    def clear_ids(self) -> None:
        self.passes[1].clear(0.0, 0.0, 0.0, 0.0, depth=1.0)

    def read_gray(self, ctx) -> np.ndarray:
        """Average the grey samples (resolve) and read them."""
        w, h = self.size
        ctx.copy_framebuffer(self._gray, self.passes[0])
        return np.frombuffer(self._gray.read(components=1, dtype="f4"), dtype=np.float32).reshape(h, w)

    def read_ids_depth(self) -> tuple[np.ndarray, np.ndarray]:
        w, h = self.size
        ids = np.frombuffer(self._ids.read(components=1, dtype="i4"), dtype=np.int32).reshape(h, w)
        depth = np.frombuffer(self._depth.read(components=1, dtype="f4"), dtype=np.float32).reshape(h, w)
        return ids, depth

    def release(self) -> None:
        for fb in self.passes + (self._gray, self._ids, self._depth):
            fb.release()
        for r in self._resources:
            r.release()


def _pinhole_canvas(camera: CameraModel) -> tuple[tuple[float, float], tuple[int, int]]:
    """The pinhole canvas (origin pixel, size) that covers the distorted image, with a 2 px margin."""
    if not camera.has_distortion:
        return (0.0, 0.0), (camera.width, camera.height)
    w, h = camera.width, camera.height
    border = np.concatenate(
        [
            np.stack([np.linspace(0, w - 1, 64), np.zeros(64)], 1),
            np.stack([np.linspace(0, w - 1, 64), np.full(64, h - 1)], 1),
            np.stack([np.zeros(64), np.linspace(0, h - 1, 64)], 1),
            np.stack([np.full(64, w - 1), np.linspace(0, h - 1, 64)], 1),
        ]
    )
    ideal = camera.undistort_pixels(border)
    lo = np.floor(ideal.min(axis=0)) - 2
    hi = np.ceil(ideal.max(axis=0)) + 2
    size = (int(hi[0] - lo[0] + 1), int(hi[1] - lo[1] + 1))
    return (float(lo[0]), float(lo[1])), size


def _distortion_maps(camera: CameraModel, origin: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """For every distorted output pixel, where it lies on the pinhole canvas (cv2.remap maps)."""
    u, v = np.meshgrid(np.arange(camera.width, dtype=np.float64), np.arange(camera.height, dtype=np.float64))
    ideal = camera.undistort_pixels(np.stack([u.ravel(), v.ravel()], 1))
    mx = (ideal[:, 0] - origin[0]).reshape(camera.height, camera.width).astype(np.float32)
    my = (ideal[:, 1] - origin[1]).reshape(camera.height, camera.width).astype(np.float32)
    return mx, my
