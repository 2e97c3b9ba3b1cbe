import logging
import os
import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import trimesh

from service.core.errors import UserError
from setup_tools.cad.export import export_mesh, solids
from setup_tools.cad.loading import connected_pieces, load_cad, read_cad
from setup_tools.cad.mesh import BODY, METAL, PLASTIC, UNLABELLED, PartMesh, concatenate

DATA = Path(__file__).resolve().parents[2] / "data"
# Written by export_mesh(two_lead_part(), SHIPPED_STEP); test_shipped_step_file checks
# that today's writer still produces the same geometry.
SHIPPED_STEP = DATA / "two_lead_component.step"

# The shipped part: an 8 x 4 x 6 mm body on z in [0, 6], two 0.5 mm square leads
# 10 mm long at x = -2.54 and +2.54, so the whole is x [-4, 4], y [-2, 2], z [-10, 6].
BOUNDS = np.array([[-4.0, -2.0, -10.0], [4.0, 2.0, 6.0]])


def box(extents, centre, label, group):
    m = trimesh.creation.box(extents=extents)
    m.apply_translation(centre)
    n = len(m.faces)
    return PartMesh(
        name="piece",
        vertices_mm=m.vertices,
        faces=m.faces,
        face_labels=np.full(n, label),
        face_materials=np.full(n, PLASTIC if label == BODY else METAL),
        face_groups=np.full(n, group),
    )


def two_lead_part(name="two_lead_component"):
    """A body and two square-section pins as three separate pieces."""
    return concatenate(
        name,
        [
            box((8, 4, 6), (0, 0, 3), BODY, 0),
            box((0.5, 0.5, 10), (-2.54, 0, -5), 1, 1),
            box((0.5, 0.5, 10), (2.54, 0, -5), 2, 2),
        ],
    )


def area(part):
    a, b, c = (part.vertices_mm[part.faces[:, i]] for i in range(3))
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1).sum()


def assert_single_line_naming(error, path):
    message = str(error.value)
    assert Path(path).name in message
    assert "\n" not in message and "Traceback" not in message and "\x1b" not in message


# ---------------------------------------------------------------- round trips


@pytest.mark.parametrize("ext", ["stl", "ply", "obj", "glb", "step"])
def test_round_trip_keeps_geometry_in_mm(tmp_path, ext):
    part = two_lead_part()
    loaded = read_cad(export_mesh(part, tmp_path / f"part.{ext}"))
    got = loaded.part
    np.testing.assert_allclose(got.bounds_mm(), BOUNDS, atol=1e-3)
    assert abs(area(got) - area(part)) < 1e-3 * area(part)
    assert (got.face_labels == UNLABELLED).all() and (got.face_materials == PLASTIC).all()
    assert got.name == "part"
    if ext in ("stl", "ply"):
        assert got.face_groups is None and loaded.group_names == ()
    else:
        assert loaded.group_names == ("body", "pin 1", "pin 2")
        np.testing.assert_array_equal(np.bincount(got.face_groups), [12, 12, 12])


def test_step_written_reads_back_solid_for_solid(tmp_path):
    part = two_lead_part()
    path = export_mesh(part, tmp_path / "part.step")
    text = path.read_text()
    assert text.startswith("ISO-10303-21;") and "SI_UNIT(.MILLI.,.METRE.)" in text
    assert text.count("FACETED_BREP(") == 3 and "'pin 2'" in text
    got = load_cad(path)
    assert len(np.unique(got.face_groups)) == 3
    for k in range(3):
        np.testing.assert_allclose(
            got.submesh(got.face_groups == k).bounds_mm(),
            part.submesh(part.face_groups == k).bounds_mm(),
            atol=1e-3,
        )
    assert abs(area(got) - area(part)) < 1e-3 * area(part)


def test_step_without_groups_writes_connected_pieces_named_from_labels(tmp_path):
    part = replace(two_lead_part(), face_groups=None)
    assert [name for name, _ in solids(part)] == ["body", "pin 1", "pin 2"]
    loaded = read_cad(export_mesh(part, tmp_path / "part.stp"))
    assert loaded.group_names == ("body", "pin 1", "pin 2")


def test_group_of_separate_pieces_is_one_product_of_several_solids(tmp_path):
    # e.g. a header's plastic body and the pin stubs above it, all labelled BODY
    part = two_lead_part()
    part = replace(part, face_groups=np.where(part.face_groups == 2, 0, part.face_groups))
    step = export_mesh(part, tmp_path / "part.step")
    text = step.read_text()
    assert text.count("NEXT_ASSEMBLY_USAGE_OCCURRENCE(") == 2 and text.count("FACETED_BREP(") == 3
    assert read_cad(step).group_names == ("solid 1 [1]", "solid 1 [2]", "pin 1")
    # mesh formats keep the group whole
    assert read_cad(export_mesh(part, tmp_path / "part.glb")).group_names == ("solid 1", "pin 1")


def test_unlabelled_groups_are_named_solids():
    part = replace(two_lead_part(), face_labels=np.full(36, UNLABELLED))
    assert [name for name, _ in solids(part)] == ["solid 1", "solid 2", "solid 3"]
    body_twice = replace(two_lead_part(), face_labels=np.zeros(36))
    assert [name for name, _ in solids(body_twice)] == ["body", "body (2)", "body (3)"]


def test_shipped_step_file(tmp_path, capfd):
    assert SHIPPED_STEP.stat().st_size < 50_000
    loaded = read_cad(SHIPPED_STEP)
    assert capfd.readouterr() == ("", "")  # OpenCascade says nothing on the console
    assert loaded.units_source == "file"
    assert loaded.group_names == ("body", "pin 1", "pin 2")
    np.testing.assert_allclose(loaded.part.bounds_mm(), BOUNDS, atol=1e-3)
    pins = [loaded.part.submesh(loaded.part.face_groups == k).bounds_mm() for k in (1, 2)]
    for pin, x in zip(pins, (-2.54, 2.54)):
        np.testing.assert_allclose(pin, [[x - 0.25, -0.25, -10], [x + 0.25, 0.25, 0]], atol=1e-3)
    # the writer today produces the same geometry as the shipped file
    fresh = load_cad(export_mesh(two_lead_part(), tmp_path / "fresh.step"))
    np.testing.assert_allclose(fresh.bounds_mm(), loaded.part.bounds_mm(), atol=1e-9)
    assert len(fresh.faces) == len(loaded.part.faces)


def test_step_solids_of_one_product_become_groups(tmp_path):
    # CAD files often put every solid in one product; cascadio then merges them into
    # one mesh and the loader recovers them as connected pieces.  Rewire our assembly
    # so the top product's shape is one representation holding all three breps.
    text = export_mesh(two_lead_part(), tmp_path / "part.step").read_text()
    header, rest = text.split("DATA;\n")
    lines = rest.split("\nENDSEC;")[0].splitlines()
    breps = [line.split("=")[0] for line in lines if "=FACETED_BREP(" in line]
    top_shape = re.search(r"=SHAPE_DEFINITION_REPRESENTATION\((#\d+),", text).group(1)
    context = re.search(r"=SHAPE_REPRESENTATION\('[^']*',\(#\d+\),(#\d+)\)", text).group(1)
    assembly = r"SHAPE_DEFINITION_REPRESENTATION|NEXT_ASSEMBLY|CONTEXT_DEPENDENT|RELATIONSHIP"
    lines = [line for line in lines if not re.search(assembly, line)]
    lines += [
        f"#900001=FACETED_BREP_SHAPE_REPRESENTATION('part',({','.join(breps)}),{context});",
        f"#900002=SHAPE_DEFINITION_REPRESENTATION({top_shape},#900001);",
    ]
    single = tmp_path / "single.step"
    single.write_text(header + "DATA;\n" + "\n".join(lines) + "\nENDSEC;\nEND-ISO-10303-21;\n")
    loaded = read_cad(single)
    assert loaded.group_names == tuple(f"two_lead_component [{k}]" for k in (1, 2, 3))
    np.testing.assert_array_equal(np.bincount(loaded.part.face_groups), [12, 12, 12])
    np.testing.assert_allclose(loaded.part.bounds_mm(), BOUNDS, atol=1e-3)


# ---------------------------------------------------------------- units


def test_stl_in_metres_or_inches_with_units_argument(tmp_path):
    part = two_lead_part()
    for units, mm_per_unit in (("m", 1000.0), ("in", 25.4)):
        scaled = replace(part, vertices_mm=part.vertices_mm / mm_per_unit)
        path = export_mesh(scaled, tmp_path / f"in_{units}.stl")
        loaded = read_cad(path, units=units)
        assert loaded.units_source == "argument" and loaded.mm_per_unit == mm_per_unit
        np.testing.assert_allclose(loaded.part.bounds_mm(), BOUNDS, atol=1e-6)


def test_file_without_units_takes_them_from_its_leads_else_mm(tmp_path, caplog):
    path = export_mesh(two_lead_part(), tmp_path / "part.ply")
    with caplog.at_level(logging.INFO, logger="setup_tools.cad.loading"):
        loaded = read_cad(path)
        load_cad(path)
    assert (loaded.units, loaded.units_source) == ("mm", "geometry")
    assert "leads' widths say mm" in caplog.text and "from geometry" in caplog.text
    part = two_lead_part()
    body = part.submesh(part.face_labels == BODY)  # no leads: nothing to tell the units by
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="setup_tools.cad.loading"):
        loaded = read_cad(export_mesh(body, tmp_path / "body.ply"))
    assert (loaded.units, loaded.units_source) == ("mm", "default")
    assert "assuming mm" in caplog.text


def test_glb_is_metres_by_the_file_and_an_explicit_argument_wins(tmp_path, caplog):
    path = export_mesh(two_lead_part(), tmp_path / "part.glb")
    loaded = read_cad(path)
    assert loaded.units_source == "file" and loaded.mm_per_unit == 1000.0
    with caplog.at_level(logging.WARNING, logger="setup_tools.cad.loading"):
        as_mm = read_cad(path, units="mm")
    assert as_mm.units_source == "argument"
    np.testing.assert_allclose(as_mm.part.bounds_mm(), BOUNDS / 1000.0, atol=1e-9)
    assert "the file states meters" in caplog.text


def test_step_carries_its_own_units(tmp_path):
    path = export_mesh(two_lead_part(), tmp_path / "part.step")
    # the same numbers declared in inches come out 25.4 times larger
    inch = tmp_path / "inch.step"
    inch.write_text(
        path.read_text().replace(
            "(LENGTH_UNIT() NAMED_UNIT(*) SI_UNIT(.MILLI.,.METRE.))",
            "(CONVERSION_BASED_UNIT('INCH',#999999) LENGTH_UNIT() NAMED_UNIT(#999998))",
        ).replace(
            "\nENDSEC;\nEND-ISO",
            "\n#999997=(LENGTH_UNIT() NAMED_UNIT(*) SI_UNIT(.MILLI.,.METRE.));"
            "\n#999998=DIMENSIONAL_EXPONENTS(1.,0.,0.,0.,0.,0.,0.);"
            "\n#999999=LENGTH_MEASURE_WITH_UNIT(LENGTH_MEASURE(25.4),#999997);\nENDSEC;\nEND-ISO",
        )
    )
    mm, inches = read_cad(path), read_cad(inch)
    assert mm.units_source == inches.units_source == "file"
    np.testing.assert_allclose(mm.part.bounds_mm(), BOUNDS, atol=1e-3)
    np.testing.assert_allclose(inches.part.bounds_mm(), BOUNDS * 25.4, atol=1e-2)
    with pytest.raises(UserError, match="states its own units") as error:
        read_cad(path, units="mm")
    assert_single_line_naming(error, path)


def test_unknown_units_string(tmp_path):
    path = export_mesh(two_lead_part(), tmp_path / "part.stl")
    with pytest.raises(UserError, match="unknown units 'cm'") as error:
        load_cad(path, units="cm")
    assert_single_line_naming(error, path)


# ---------------------------------------------------------------- structure


def test_glb_scene_transforms_and_normals(tmp_path):
    scene = trimesh.Scene()
    mesh = trimesh.creation.box(extents=(0.002, 0.004, 0.006))  # metres
    _ = mesh.vertex_normals  # cached, so the GLB carries NORMAL
    turn = trimesh.transformations.rotation_matrix(np.pi / 2, [0, 0, 1])
    turn[:3, 3] = [0.010, 0, 0]
    scene.add_geometry(mesh, node_name="a", geom_name="box")
    scene.add_geometry(mesh, node_name="b", geom_name="box", transform=turn)
    path = tmp_path / "two.glb"
    path.write_bytes(scene.export(file_type="glb"))
    loaded = read_cad(path)
    part = loaded.part
    assert sorted(loaded.group_names) == ["a", "b"]
    moved = part.submesh(part.face_groups == loaded.group_names.index("b"))
    # rotated 90 degrees about z: 4 x 2 x 6 mm, centred at x = 10 mm
    np.testing.assert_allclose(moved.bounds_mm(), [[8, -1, -3], [12, 1, 3]], atol=1e-5)
    assert part.vertex_normals is not None
    np.testing.assert_allclose(np.linalg.norm(part.vertex_normals, axis=1), 1.0, atol=1e-6)
    # each vertex normal agrees with the faces using it (outward after the transform)
    face_n = part.face_normals()
    assert (np.einsum("ij,ij->i", part.vertex_normals[part.faces[:, 0]], face_n) > 0.5).all()


@pytest.mark.parametrize("ext", ["ply", "obj", "glb"])
def test_vertex_normals_survive_formats_that_carry_them(tmp_path, ext):
    part = two_lead_part()
    m = trimesh.Trimesh(part.vertices_mm, part.faces, process=False)
    part = replace(part, vertex_normals=m.vertex_normals)
    got = load_cad(export_mesh(part, tmp_path / f"part.{ext}"))
    assert got.vertex_normals is not None
    # every loaded vertex carries the normal of the original vertex at that position
    nearest = np.argmin(np.linalg.norm(got.vertices_mm[:, None] - part.vertices_mm[None], axis=2), axis=1)
    np.testing.assert_allclose(got.vertex_normals, part.vertex_normals[nearest], atol=1e-6)


def test_stl_has_no_vertex_normals_and_is_merged(tmp_path):
    part = load_cad(export_mesh(two_lead_part(), tmp_path / "part.stl"))
    assert part.vertex_normals is None
    assert len(part.vertices_mm) == 24  # 3 boxes x 8 corners, not 3 per triangle


def test_zero_area_faces_and_unused_vertices_are_removed(tmp_path):
    part = two_lead_part()
    spare = len(part.vertices_mm)
    vertices = np.vstack([part.vertices_mm, [[50.0, 50.0, 50.0]]])  # unused after the cut
    sliver = np.array([[0, 0, 1], [spare, spare, spare], [1, 2, 1]])
    part = replace(
        part,
        vertices_mm=vertices,
        faces=np.vstack([part.faces, sliver]),
        face_labels=np.concatenate([part.face_labels, [1, 1, 2]]),
        face_materials=np.concatenate([part.face_materials, [METAL] * 3]),
        face_groups=np.concatenate([part.face_groups, [1, 1, 2]]),
    )
    loaded = load_cad(export_mesh(part, tmp_path / "part.obj"))
    assert len(loaded.faces) == 36 and len(loaded.vertices_mm) == 24
    np.testing.assert_array_equal(np.bincount(loaded.face_groups), [12, 12, 12])
    np.testing.assert_allclose(loaded.bounds_mm(), BOUNDS, atol=1e-9)


def test_latin1_text_files_load(tmp_path):
    stl = tmp_path / "latin1.stl"
    stl.write_bytes(
        "solid Gehäuse 5°\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 0 0\nvertex 0 1 0\n"
        "endloop\nendfacet\nendsolid Gehäuse 5°\n".encode("latin-1")
    )
    obj = tmp_path / "latin1.obj"
    obj.write_bytes("# Maße in mm\no Stift µ\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n".encode("latin-1"))
    for path in (stl, obj):
        np.testing.assert_allclose(load_cad(path).bounds_mm(), [[0, 0, 0], [1, 1, 0]])


def test_flat_plate_is_not_degenerate(tmp_path):
    plate = trimesh.Trimesh([[0, 0, 0], [5, 0, 0], [5, 3, 0], [0, 3, 0]], [[0, 1, 2], [0, 2, 3]], process=False)
    path = tmp_path / "plate.stl"
    path.write_bytes(plate.export(file_type="stl"))
    np.testing.assert_allclose(load_cad(path).bounds_mm(), [[0, 0, 0], [5, 3, 0]])


def test_connected_pieces_joins_duplicated_vertices():
    m = trimesh.creation.box()
    v = m.vertices[m.faces].reshape(-1, 3)  # every triangle with its own vertices
    f = np.arange(len(v)).reshape(-1, 3)
    far = v + [10, 0, 0]
    labels = connected_pieces(np.vstack([far, v]), np.vstack([f, f + len(v)]))
    np.testing.assert_array_equal(labels, [0] * 12 + [1] * 12)


# ---------------------------------------------------------------- bad input


def test_missing_file(tmp_path):
    path = tmp_path / "nope.step"
    with pytest.raises(UserError, match="no such file") as error:
        load_cad(path)
    assert_single_line_naming(error, path)


def test_directory_is_not_a_file(tmp_path):
    path = tmp_path / "folder.stl"
    path.mkdir()
    with pytest.raises(UserError, match="not a file") as error:
        load_cad(path)
    assert_single_line_naming(error, path)


def test_unsupported_extension_lists_the_supported(tmp_path):
    path = tmp_path / "part.iges"
    path.write_text("whatever")
    with pytest.raises(UserError, match=r"unsupported file type '\.iges'.*\.step.*\.stl") as error:
        load_cad(path)
    assert_single_line_naming(error, path)


@pytest.mark.parametrize(
    "ext, expected",
    [
        ("stl", "no triangles"),
        ("step", "not a readable STEP file"),
        ("stp", "not a readable STEP file"),
        ("glb", "cannot read as GLB"),
        ("ply", "cannot read as PLY"),
        ("obj", "no triangles"),
    ],
)
def test_garbage_bytes(tmp_path, capfd, ext, expected):
    path = tmp_path / f"garbage.{ext}"
    path.write_bytes(bytes(range(256)) * 4 + b"\n solid facet vertex 1 2 \n")
    with pytest.raises(UserError, match=expected) as error:
        load_cad(path)
    assert_single_line_naming(error, path)
    out, err = capfd.readouterr()
    assert out == "" and err == ""  # OpenCascade's console chatter is captured, not printed


@pytest.mark.parametrize("ext", ["stl", "step", "glb", "obj"])
def test_empty_file(tmp_path, ext):
    path = tmp_path / f"empty.{ext}"
    path.write_bytes(b"")
    with pytest.raises(UserError, match="empty") as error:
        load_cad(path)
    assert_single_line_naming(error, path)


def test_stl_without_triangles(tmp_path):
    path = tmp_path / "none.stl"
    path.write_bytes(bytes(80) + (0).to_bytes(4, "little"))
    with pytest.raises(UserError, match="no triangles") as error:
        load_cad(path)
    assert_single_line_naming(error, path)


def test_step_without_shapes(tmp_path):
    text = export_mesh(two_lead_part(), tmp_path / "part.step").read_text()
    path = tmp_path / "shapeless.step"
    path.write_text(text.split("DATA;\n")[0] + "DATA;\n#1=CARTESIAN_POINT('',(0.,0.,0.));\nENDSEC;\nEND-ISO-10303-21;\n")
    with pytest.raises(UserError, match="shapeless.step") as error:
        load_cad(path)
    assert_single_line_naming(error, path)


def test_only_degenerate_triangles(tmp_path):
    path = tmp_path / "flat.stl"
    path.write_text(
        "solid flat\n"
        + "facet normal 0 0 0\nouter loop\nvertex 0 0 0\nvertex 1 1 1\nvertex 2 2 2\nendloop\nendfacet\n" * 3
        + "endsolid flat\n"
    )
    with pytest.raises(UserError, match="zero area") as error:
        load_cad(path)
    assert_single_line_naming(error, path)


@pytest.mark.parametrize("bad", ["nan", "inf"])
def test_non_finite_vertices(tmp_path, bad):
    path = tmp_path / "bad.obj"
    path.write_text(f"v 0 0 0\nv 1 0 0\nv 0 1 0\nv {bad} 0 1\nf 1 2 3\nf 1 2 4\n")
    with pytest.raises(UserError, match="NaN or infinite") as error:
        load_cad(path)
    assert_single_line_naming(error, path)


# ---------------------------------------------------------------- export errors


def test_export_unsupported_extension(tmp_path):
    path = tmp_path / "part.iges"
    with pytest.raises(UserError, match=r"cannot export to '\.iges'.*\.step") as error:
        export_mesh(two_lead_part(), path)
    assert_single_line_naming(error, path)
    assert not path.exists()


def test_export_format_overrides_extension(tmp_path):
    path = export_mesh(two_lead_part(), tmp_path / "part.dat", format="step")
    assert path.read_text().startswith("ISO-10303-21;")
    with pytest.raises(UserError, match="unknown export format 'dxf'"):
        export_mesh(two_lead_part(), tmp_path / "part.dxf", format="dxf")


def test_export_into_missing_folder(tmp_path):
    path = tmp_path / "absent" / "part.stl"
    with pytest.raises(UserError, match="does not exist") as error:
        export_mesh(two_lead_part(), path)
    assert_single_line_naming(error, path)


def test_export_replaces_a_file_with_the_usual_permissions(tmp_path):
    path = tmp_path / "part.glb"
    path.write_text("old")
    export_mesh(two_lead_part(), path)
    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask
    assert sorted(p.name for p in tmp_path.iterdir()) == ["part.glb"]
    assert load_cad(path).face_groups is not None


def test_failed_write_leaves_the_old_file_and_no_temp(tmp_path, monkeypatch):
    path = tmp_path / "part.step"
    path.write_text("old")

    def fail(fd):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fsync", fail)
    with pytest.raises(UserError, match="No space left") as error:
        export_mesh(two_lead_part(), path)
    assert_single_line_naming(error, path)
    assert path.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["part.step"]


def test_units_stated_in_a_glb_extra(tmp_path):
    # trimesh writes non-metre units as a mesh extra; they are honoured, and an
    # unknown name must be overridden by the caller
    def glb_in(units, name):
        mesh = trimesh.creation.box(extents=(2, 4, 6))
        mesh.units = units
        path = tmp_path / name
        path.write_bytes(mesh.export(file_type="glb"))
        return path

    loaded = read_cad(glb_in("inches", "inches.glb"))
    assert (loaded.units, loaded.mm_per_unit, loaded.units_source) == ("inches", 25.4, "file")
    np.testing.assert_allclose(loaded.part.bounds_mm(), [[-25.4, -50.8, -76.2], [25.4, 50.8, 76.2]], atol=1e-4)
    odd = glb_in("furlongs", "odd.glb")
    with pytest.raises(UserError, match="unknown units 'furlongs'") as error:
        read_cad(odd)
    assert_single_line_naming(error, odd)
    assert read_cad(odd, units="mm").units_source == "argument"


def test_step_reals_always_carry_a_decimal_point():
    from setup_tools.cad.export import _real

    assert [_real(x) for x in (5.0, -0.0, 1e-07, 2.5e20, 0.1)] == ["5.0", "-0.0", "1.E-07", "2.5E+20", "0.1"]
    assert float(_real(1e-07)) == 1e-07
