"""Bundles with several views (schema 3): each view's own camera, pose, window, pin looks and arrays; a
one-view bundle of schema 2 still loads; a view that does not fit the manifest is refused naming it."""


import numpy as np
import pytest
from bundle_support import arrays, manifest, two_view_arrays, two_view_manifest

from service.bundle.archive import read_bundle, write_bundle
from service.bundle.contract import SCHEMA_VERSION, check_manifest, view_arrays, view_count, view_manifest


def test_a_two_view_bundle_round_trips_and_each_view_reads_as_a_one_view_manifest(tmp_path):
    b = read_bundle(write_bundle(tmp_path / "two.pinb", two_view_manifest(), two_view_arrays(fill=1.0)))
    m = b.manifest
    assert view_count(m) == 2 and m["schema_version"] == SCHEMA_VERSION
    side = view_manifest(m, 1)
    assert side["inspection_pose"]["name"] == "side" and side["inspection"]["guard_band_mm"] == 0.02
    assert side["inspection_pose"]["cam_T_g"][2][3] == 150.0 and side["inspection_pose"]["cam_T_g"][0][2] == -1.0
    assert [p["allowed_deviation_mm"] for p in side["pins"]] == [0.2, 0.2]  # pin truth from the manifest, look from the view
    assert view_manifest(m, 0) is m
    np.testing.assert_array_equal(view_arrays(b.arrays, 1)["tmpl_points_obj"], np.full((6, 3), 1.0, np.float32))


def test_a_schema_2_bundle_is_a_one_view_bundle(tmp_path):
    old = {**manifest(), "schema_version": 2}
    b = read_bundle(write_bundle(tmp_path / "old.pinb", old, arrays()))
    assert view_count(b.manifest) == 1 and b.manifest["views"] is None
    with pytest.raises(ValueError, match="views: schema 2 bundles hold one view"):
        check_manifest({**two_view_manifest(), "schema_version": 2}, "m")


def test_a_view_must_list_the_manifests_pins_once_each(tmp_path):
    m = two_view_manifest()
    m["views"][0]["pins"] = [{"index": 1}]
    with pytest.raises(ValueError, match=r"views\[0\]\.pins: must list the manifest's pins \[1, 2\] once each"):
        check_manifest(m, "m")
    m = two_view_manifest()
    m["views"][0]["name"] = "front"
    with pytest.raises(ValueError, match=r"views\[0\]\.name: view 'front' appears twice"):
        check_manifest(m, "m")
    m = two_view_manifest()
    m["views"][0]["window"] = [8, 8, 90, 52]
    with pytest.raises(ValueError, match=r"views\[0\]\.window: .* reaches outside the 80x60 image"):
        check_manifest(m, "m")


def test_a_views_arrays_are_checked_like_the_first_views(tmp_path):
    a = two_view_arrays()
    del a["view1_tmpl_labels"]
    with pytest.raises(ValueError, match="missing array 'view1_tmpl_labels'"):
        write_bundle(tmp_path / "x.pinb", two_view_manifest(), a)
    a = two_view_arrays()
    a["view1_tmpl_labels"] = np.array([0, 0, 1, 1, 2, 7], np.int16)
    with pytest.raises(ValueError, match="view1_tmpl_labels name a pin the manifest does not list"):
        write_bundle(tmp_path / "x.pinb", two_view_manifest(), a)
    a = {**arrays(), **{f"view2_{k}": v for k, v in arrays().items()}}
    with pytest.raises(ValueError, match="missing array 'view1_"):
        write_bundle(tmp_path / "x.pinb", two_view_manifest(), a)
