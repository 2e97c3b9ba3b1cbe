"""The renderer against an independent projection: cv2.projectPoints of the mesh vertices."""

import cv2
import numpy as np
import pytest
import trimesh

from service.core import transforms as T
from service.core.camera_model import CameraModel
from setup_tools.cad.mesh import METAL, PLASTIC, PartMesh
from setup_tools.sim.render import Lighting, Renderer, RenderItem


def _mesh() -> PartMesh:
    """A capsule-like body with a thin lead: round and straight silhouettes, two materials."""
    body = trimesh.creation.cylinder(radius=2.5, height=8.0, sections=48)
    lead = trimesh.creation.box(extents=(0.5, 0.5, 20.0))
    lead.apply_translation((1.27, 0.0, -14.0))
    parts = [body, lead]
    v = np.concatenate([p.vertices for p in parts])
    f = np.concatenate([body.faces, lead.faces + len(body.vertices)])
    mats = np.concatenate([np.full(len(body.faces), PLASTIC), np.full(len(lead.faces), METAL)])
    labels = np.concatenate([np.zeros(len(body.faces)), np.ones(len(lead.faces))])
    return PartMesh("probe", v, f, labels, mats)


def _projected_mask(camera: CameraModel, mesh: PartMesh, cam_T_obj: np.ndarray, *, sub: int = 9) -> np.ndarray:
    """Silhouette from cv2.projectPoints + cv2.fillConvexPoly, no OpenGL.

    OpenCV fills every pixel a triangle touches, so it fills at ``sub`` x resolution and
    keeps the sub-pixel at each pixel centre: pixel u -> sub-pixel sub*u + sub//2.
    """
    p = T.apply(cam_T_obj, mesh.vertices_mm)
    uv, _ = cv2.projectPoints(p, np.zeros(3), np.zeros(3), camera.K, camera.dist)
    uv = uv.reshape(-1, 2) * sub + sub // 2
    lo = np.floor(uv.min(axis=0)).astype(int) - sub
    hi = np.ceil(uv.max(axis=0)).astype(int) + sub
    fine = np.zeros((hi[1] - lo[1], hi[0] - lo[0]), np.uint8)
    tris = np.round((uv[mesh.faces] - lo) * 16).astype(np.int32)
    for tri in tris:  # one by one: fillPoly of a list would cancel overlaps (even-odd rule)
        cv2.fillConvexPoly(fine, tri, 1, lineType=cv2.LINE_8, shift=4)
    mask = np.zeros((camera.height, camera.width), bool)
    v, u = np.nonzero(fine)
    u, v = u + lo[0], v + lo[1]
    centre = (u % sub == sub // 2) & (v % sub == sub // 2)
    mask[v[centre] // sub, u[centre] // sub] = True
    return mask


def _pose(angle_deg: float) -> np.ndarray:
    return T.translation(3.0, -5.0, 150.0) @ T.rot_x(np.radians(80)) @ T.rot_z(np.radians(angle_deg))


@pytest.mark.parametrize("dist", [np.zeros(5), np.array([-0.08, 0.05, 0.001, -0.001, 0.0])])
def test_silhouette_matches_independent_projection(dist):
    camera = CameraModel(K=CameraModel.default().K, dist=dist, width=1920, height=1080)
    mesh = _mesh()
    with Renderer(camera) as r:
        for angle in (0.0, 33.0):
            cam_T_obj = _pose(angle)
            out = r.render([RenderItem(mesh, cam_T_obj)])
            rendered = out.face_id >= 0
            expected = _projected_mask(camera, mesh, cam_T_obj)
            iou = (rendered & expected).sum() / (rendered | expected).sum()
            assert iou >= 0.99, f"IoU {iou:.4f} at {angle} deg, dist {dist}"


def test_depth_and_face_ids_are_consistent_with_the_geometry():
    camera = CameraModel.default()
    mesh = _mesh()
    cam_T_obj = _pose(0.0)
    with Renderer(camera) as r:
        out = r.render([RenderItem(mesh, cam_T_obj)])
    fg = out.face_id >= 0
    assert np.all(out.depth_mm[~fg] == 0) and np.all(out.face_id[~fg] == -1)
    # every visible pixel's depth lies on the plane of the face the id names
    v, u = np.nonzero(fg)
    pick = np.random.default_rng(0).choice(len(u), 500, replace=False)
    u, v = u[pick], v[pick]
    faces = out.face_id[v, u]
    p = T.apply(cam_T_obj, mesh.vertices_mm)[mesh.faces[faces]]  # (N, 3, 3) camera frame
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    rays = np.stack([(u - camera.K[0, 2]) / camera.K[0, 0], (v - camera.K[1, 2]) / camera.K[1, 1], np.ones(len(u))], 1)
    z_plane = np.einsum("ij,ij->i", n, p[:, 0]) / np.einsum("ij,ij->i", n, rays)
    np.testing.assert_allclose(out.depth_mm[v, u], z_plane, atol=0.05)
    # the lead (label 1) is metal and shows up where the labels say
    labels = out.label_image(0, mesh.face_labels)
    assert (labels == 1).sum() > 500 and (labels == 0).sum() > 5000


def test_backlight_shows_dark_silhouettes_on_a_bright_background():
    camera = CameraModel.default()
    mesh = _mesh()
    with Renderer(camera) as r:
        front = r.render([RenderItem(mesh, _pose(0))], lighting=Lighting("front"))
        back = r.render([RenderItem(mesh, _pose(0))], lighting=Lighting("backlight"))
    fg = back.face_id >= 0
    assert back.gray[~fg].mean() > 0.9 > 0.3 > back.gray[fg].mean()
    assert front.gray[fg].mean() > front.gray[~fg].mean()
    # anti-aliasing: edge pixels take values between object and background
    edge = cv2.dilate(fg.astype(np.uint8), np.ones((3, 3))) - cv2.erode(fg.astype(np.uint8), np.ones((3, 3)))
    levels = back.gray[edge.astype(bool)]
    assert np.mean((levels > 0.2) & (levels < 0.85)) > 0.3


def test_two_renderers_alive_at_once_each_draw_their_own_frame():
    camera = CameraModel.default()
    mesh = _mesh()
    items = [RenderItem(mesh, _pose(0.0))]
    with Renderer(camera, jitter=1) as first:
        alone = first.render(items).gray
        with Renderer(camera, jitter=1) as second:  # the newest context is the current one
            second.render([RenderItem(mesh, _pose(33.0))])
            assert np.array_equal(first.render(items).gray, alone)


@pytest.mark.parametrize("model", ["phong", "heldout"])
def test_ids_and_depth_alone_are_those_of_the_full_render(model):
    """``gray=False`` skips the grey passes only: the unshaded id / depth pass gives the same ids and depth
    as a full render, with either shading model drawn before it (each model is its own program)."""
    camera = CameraModel.default()
    mesh = _mesh()
    items = [RenderItem(mesh, _pose(12.0))]
    with Renderer(camera) as r:
        full = r.render(items, lighting=Lighting(model=model))
        alone = r.render(items, lighting=Lighting(model=model), gray=False)
        again = r.render(items, lighting=Lighting(model=model))
    assert alone.gray is None and (full.face_id >= 0).sum() > 5000
    assert np.array_equal(alone.face_id, full.face_id) and np.array_equal(alone.depth_mm, full.depth_mm)
    assert np.array_equal(again.gray, full.gray)  # an ids-only frame leaves no state behind
