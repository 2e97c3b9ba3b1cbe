"""Rendered frames of a part in the fingers for tests of the pin measurement: noisy, at given in-hand offsets."""

from __future__ import annotations

from setup_tools.build.pin_models import STANDARD_DISTURBANCES
from setup_tools.sim.scene import CellScene, InHandState
from setup_tools.sim.sensor import Sensor


def frames_at(renderer, cell, part, grasp, pose, meshes: dict, offsets, rng) -> dict:
    """{kind: [(8-bit image with the standard disturbances, true g_T_obj)]} of each ``meshes[kind]`` at every
    in-hand (dx mm, dy mm, dtheta deg) of ``offsets``, seen from ``pose``."""
    scene, sensor = CellScene(cell, part, grasp, pose), Sensor(cell.camera.width, cell.camera.height)
    out = {}
    for kind, mesh in meshes.items():
        out[kind] = []
        for off in offsets:
            g_T_obj = InHandState(*off).g_T_obj(grasp)
            r = renderer.render(scene.items(mesh, g_T_obj), lighting=cell.lighting)
            image = sensor.expose(r.gray, STANDARD_DISTURBANCES.draw(rng), bit_depth=8, rng=rng, content=r.content)
            out[kind].append((image, g_T_obj))
    return out
