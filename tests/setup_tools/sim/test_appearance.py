"""Appearance: cell materials and lights reach the picture, the defaults are today's look, the held-out
shading is a different picture of the same geometry, and random looks stay inside their ranges."""

from dataclasses import replace

import cv2
import numpy as np
import pytest

from setup_tools.cad.mesh import METAL, PLASTIC
from setup_tools.cell.description import default_cell, load_cell
from setup_tools.cell.grasp import default_grasp
from setup_tools.parts import make_part
from setup_tools.sim.appearance import AppearanceRange
from setup_tools.sim.render import Light, Lighting, Material, Renderer
from setup_tools.sim.scene import CellScene, InHandState

EXPLICIT_DEFAULTS = f"""
lighting:
  mode: front
  background: 0.12
  ambient: 0.05
  lights:
    - {{off_axis_deg: 0, around_deg: 0, power: 0.55}}
    - {{off_axis_deg: {float(np.degrees(np.arctan2(1.0, 0.6)))!r}, around_deg: 0, power: 0.35}}
materials:
  plastic: {{albedo: 0.45, specular: 0.15, shininess: 12}}
  metal: {{albedo: 0.45, specular: 0.85, shininess: 40}}
  fingers: {{albedo: 0.30, specular: 0.10, shininess: 8}}
"""


@pytest.fixture(scope="module")
def dsub():
    """The DE-9 in the fingers (plastic and metal body parts, metal pins), its scene and a renderer."""
    cell = default_cell()
    part = make_part("dsub9")
    grasp = default_grasp(part, cell.gripper)
    scene = CellScene(cell, part, grasp, cell.pose(None))
    with Renderer(cell.camera, jitter=1) as r:
        yield r, scene, scene.items(part, InHandState(0.7, -0.4, 3.0).g_T_obj(grasp))


def _interior(result, items, code: int) -> np.ndarray:
    """Pixels at least 2 px inside faces of material ``code`` of ``items`` (the first items rendered),
    so that no edge blends in."""
    materials = np.concatenate([it.mesh.face_materials for it in items])
    fg = (result.face_id >= 0) & (result.face_id < len(materials))
    mask = np.zeros(fg.shape, np.uint8)
    mask[fg] = materials[result.face_id[fg]] == code
    return cv2.erode(mask, np.ones((5, 5), np.uint8)).astype(bool)


def _far_background(result) -> np.ndarray:
    """Background pixels more than 2 px from anything rendered (no anti-aliased edge)."""
    return ~cv2.dilate((result.face_id >= 0).astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)


def test_explicit_default_keys_render_exactly_the_default_look(tmp_path, dsub):
    r, _, items = dsub
    f = tmp_path / "cell.yaml"
    f.write_text(EXPLICIT_DEFAULTS)
    explicit = load_cell(f).lighting
    assert explicit.to_dict() == Lighting().to_dict()
    a = r.render(items, lighting=default_cell().lighting)
    b = r.render(items, lighting=explicit)
    assert np.array_equal(a.gray, b.gray) and np.array_equal(a.face_id, b.face_id)


def test_a_material_changes_only_its_own_pixels_and_the_background_is_the_level_asked(dsub):
    r, _, items = dsub
    base = Lighting()
    shiny = replace(base, background=0.4, materials=replace(base.materials, metal=Material(0.9, 0.85, 40.0)))
    a, b = r.render(items, lighting=base), r.render(items, lighting=shiny)
    metal, plastic = _interior(a, items, METAL), _interior(a, items, PLASTIC)
    assert metal.sum() > 500 and plastic.sum() > 5000
    assert np.array_equal(a.gray[plastic], b.gray[plastic])
    assert np.all(b.gray[metal] > a.gray[metal])
    assert np.all(b.gray[_far_background(b)] == np.float32(0.4))


def test_a_light_from_image_right_lights_the_right_flank_of_a_round_body():
    cell = default_cell()
    part = make_part("led5mm")
    grasp = default_grasp(part, cell.gripper)
    scene = CellScene(cell, part, grasp, cell.pose(None))
    items = scene.items(part, grasp.g_T_obj)
    with Renderer(cell.camera, jitter=1) as r:
        sides = []
        for around in (90.0, 270.0):  # image right, image left
            lit = Lighting(lights=(Light(60.0, around, 0.8),))
            res = r.render(items, lighting=lit)
            body = _interior(res, items[:1], PLASTIC)  # the part only: its face ids come first
            v, u = np.nonzero(body)
            centre = np.median(u)
            sides.append((res.gray[v[u > centre + 5], u[u > centre + 5]].mean(), res.gray[v[u < centre - 5], u[u < centre - 5]].mean()))
    (right_lit_r, right_lit_l), (left_lit_r, left_lit_l) = sides
    assert right_lit_r > right_lit_l + 0.2 and left_lit_l > left_lit_r + 0.2


def test_held_out_shading_is_a_different_picture_of_the_same_scene(dsub):
    r, _, items = dsub
    phong = r.render(items, lighting=Lighting())
    held = r.render(items, lighting=Lighting(model="heldout"))
    assert np.array_equal(phong.face_id, held.face_id) and np.array_equal(phong.depth_mm, held.depth_mm)
    fg = phong.face_id >= 0
    far = _far_background(phong)
    assert np.array_equal(phong.gray[far], held.gray[far])
    assert np.all(np.isfinite(held.gray)) and held.gray.min() >= 0
    diff = np.abs(phong.gray[fg] - held.gray[fg])
    assert diff.mean() > 0.03 and np.mean(diff > 0.02) > 0.5
    with pytest.raises(ValueError, match="shading model must be one of phong, heldout"):
        Lighting(model="toon")


def test_random_looks_stay_in_their_ranges_and_repeat_with_the_seed():
    ranges = AppearanceRange()
    looks = [ranges.draw(np.random.default_rng(7), Lighting()) for _ in range(2)]
    assert looks[0] == looks[1]
    draws = [ranges.draw(np.random.default_rng(s), Lighting(mode=m)) for s in range(40) for m in ("front", "backlight")]
    for look in draws:
        m = look.materials
        assert 0.1 <= m.plastic.albedo <= 0.9 and 0.5 <= m.metal.albedo <= 1.0 and 0.02 <= m.fingers.albedo <= 0.95
        assert 5.0 <= m.metal.shininess <= 200.0 and 0.1 <= m.metal.specular <= 1.0
        lo, hi = ranges.background_range(look.mode)
        assert lo <= look.background <= hi
        assert len(look.active_lights) == 2 and all(0 <= x.off_axis_deg <= 40.0 for x in look.active_lights)
    assert len({d.materials.plastic.albedo for d in draws}) == len(draws) // 2  # one draw per seed
    front = [d for d in draws if d.mode == "front"]
    assert max(d.background for d in front) <= 0.6 < min(d.background for d in draws if d.mode == "backlight")


def test_a_cell_whose_lights_are_described_keeps_their_directions_and_draws_the_rest():
    """``light_cone_deg=None``: a commissioned cell's lights stay where the cell file puts them; their
    power, the materials and the background are still unknown."""
    cell_lights = (Light(12.0, 200.0, 0.5), Light(35.0, 10.0, 0.3))
    base = Lighting(lights=cell_lights)
    ranges = AppearanceRange(light_cone_deg=None)
    for seed in range(10):
        look = ranges.draw(np.random.default_rng(seed), base)
        assert [(x.off_axis_deg, x.around_deg) for x in look.lights] == [(12.0, 200.0), (35.0, 10.0)]
        assert all(0.5 * c.power <= x.power <= 1.5 * c.power for x, c in zip(look.lights, cell_lights))
        assert look.materials != base.materials and 0.05 <= look.background <= 0.6
