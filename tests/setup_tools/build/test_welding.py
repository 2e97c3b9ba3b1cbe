"""The weld over an exporter's cracks (``templates.welded``): it closes faces meshed apart and leaves a closed
surface exactly as it is (the templates' model points are where the part's edges are)."""

import numpy as np
import trimesh

from setup_tools.build.templates import WELD_MM, welded
from setup_tools.parts import make_part


def test_a_closed_part_keeps_every_vertex_where_it_is():
    """Joining every pair closer than the tolerance chained the LED dome's fine rings into one vertex (its
    template points moved by up to 0.09 mm, its commissioned camera turn by 2 deg)."""
    for name in ("led5mm", "dsub9", "cap_radial"):
        part = make_part(name)
        vertices, faces = welded(part.vertices_mm, part.faces, WELD_MM)
        corners = np.unique(part.vertices_mm, axis=0)
        assert len(vertices) == len(corners) and len(faces) == len(part.faces), name
        assert np.array_equal(np.unique(vertices, axis=0), corners), name


def test_faces_meshed_apart_with_cracks_are_joined_into_a_closed_surface():
    box = trimesh.creation.box((4.0, 2.0, 1.0))
    rng = np.random.default_rng(0)
    corners = box.vertices[box.faces].reshape(-1, 3)  # every face its own three corners, as an exporter may write
    corners = corners + rng.uniform(-0.01, 0.01, corners.shape)  # cracks of up to 0.02 mm between them
    soup = np.arange(len(corners)).reshape(-1, 3)
    assert not trimesh.Trimesh(corners, soup, process=False).is_watertight
    vertices, faces = welded(corners, soup, WELD_MM)
    closed = trimesh.Trimesh(vertices, faces, process=False)
    assert len(vertices) == 8 and closed.is_watertight
    assert np.abs(np.sort(vertices, axis=0) - np.sort(box.vertices, axis=0)).max() < 0.01
