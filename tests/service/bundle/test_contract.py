"""The declared bundle contract: a bundle missing any declared key or array, or holding one of the wrong
type, shape or range, is refused by ``read_bundle`` and ``pinspect bundle verify`` with one line naming
it; the build cannot write such a bundle."""

import copy

import numpy as np
import pytest
from bundle_support import arrays, make_bundle, manifest, repack

from service.bundle.archive import BundleError, read_bundle, write_bundle
from service.bundle.contract import ARRAYS, MANIFEST
from service.cli import main
from service.core.config_schema import ListOf, Section


def _required_paths(spec, path=()):
    """Every key path the contract requires (list items: the first item; inside optional sections: none)."""
    if isinstance(spec, Section):
        for key, sub in spec.fields.items():
            required = not sub.optional if isinstance(sub, Section) else sub.required
            if required:
                yield path + (key,)
                yield from _required_paths(sub, path + (key,))
    elif isinstance(spec, ListOf):
        yield from _required_paths(spec.item, path + (0,))


def _dotted(path) -> str:
    return "".join(f"[{p}]" if isinstance(p, int) else (f".{p}" if i else p) for i, p in enumerate(path))


def _without(doc: dict, path: tuple) -> dict:
    doc = copy.deepcopy(doc)
    node = doc
    for key in path[:-1]:
        node = node[key]
    del node[path[-1]]
    return doc


REQUIRED = list(_required_paths(MANIFEST))


def test_the_contract_declares_what_the_device_reads():
    assert {("search",), ("search", "window"), ("pins", 0, "allowed_deviation_mm"), ("inspection", "guard_band_mm"),
            ("camera", "fx"), ("grasp", "g_T_obj"), ("inspection_pose", "cam_T_g")} <= set(REQUIRED)
    assert len(REQUIRED) > 40


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    return make_bundle(tmp_path_factory.mktemp("good") / "good.pinb")


@pytest.mark.parametrize("path", REQUIRED, ids=_dotted)
def test_a_bundle_missing_a_declared_key_is_refused_naming_it(good, tmp_path, path):
    bad = repack(good, tmp_path / "bad.pinb", manifest_doc=_without(manifest(), path))
    with pytest.raises(BundleError) as e:
        read_bundle(bad)
    message = str(e.value)
    assert len(message.splitlines()) == 1
    if path != ("schema_version",):
        assert f"{_dotted(path)}: missing required" in message


@pytest.mark.parametrize("name", [a.name for a in ARRAYS])
def test_a_bundle_missing_a_declared_array_is_refused_naming_it(good, tmp_path, name):
    bad = repack(good, tmp_path / "bad.pinb", drop=(f"arrays/{name}.npy",))
    with pytest.raises(BundleError, match=f"missing array '{name}'"):
        read_bundle(bad)


@pytest.mark.parametrize("change, message", [
    (lambda m: m["pins"][0].update(allowed_deviation_mm=float("nan")), r"pins\[0\].allowed_deviation_mm: expected a number"),
    (lambda m: m.update(pins="abc"), "pins: expected a list"),
    (lambda m: m.update(pins=[]), "pins: expected at least 1 item"),
    (lambda m: m["search"].update(window=[10, 10, 5, 5]), "search.window: must be"),
    (lambda m: m["search"].update(min_score=3.0), "search.min_score: must be within 0..1"),
    (lambda m: m["part"].update(version=True), "part.version: expected a whole number"),
    (lambda m: m["part"].update(id="../../etc"), "part.id: '../../etc' is not usable as a store name"),
    (lambda m: m["inspection"].update(guard_band_mm=-1.0), "inspection.guard_band_mm: must be >= 0"),
    (lambda m: m["grasp"].update(g_T_obj=[[1, 0], [0, 1]]), "grasp.g_T_obj: expected a 4x4 matrix"),
    (lambda m: m.update(extra={"a": 1}), "extra: unknown key"),
])
def test_a_manifest_value_of_the_wrong_kind_or_range_is_refused(good, tmp_path, change, message):
    doc = manifest()
    change(doc)
    bad = repack(good, tmp_path / "bad.pinb", manifest_doc=doc)
    with pytest.raises(BundleError, match=message):
        read_bundle(bad)


@pytest.mark.parametrize("name, value, message", [
    ("tmpl_points_obj", np.zeros((6, 2), np.float32), r"shape \(6, 2\), expected \('N', 3\)"),
    ("tmpl_labels", np.zeros(6, np.float32), "dtype float32, expected kind 'i'"),
    ("tmpl_offsets", np.array([0, 5]), "tmpl_offsets must rise from 0 to the 6 model points"),
    ("tmpl_level2_index", np.array([0, 1, 2, 3, 4, 99]), "tmpl_level2_index points outside the 6 model points"),
    ("tmpl_labels", np.array([0, 0, 1, 1, 7, 7], np.int16), "tmpl_labels name a pin the manifest does not list"),
    ("finger_mask_bits", np.zeros(10, np.uint8), r"finger_mask_bits' has shape \(10,\)"),
    ("tmpl_points_obj", np.full((6, 3), np.nan, np.float32), "tmpl_points_obj' holds NaN"),
    ("surplus", np.zeros(3), "array 'surplus' is not part of schema"),
])
def test_an_array_of_the_wrong_shape_dtype_or_content_is_refused(good, tmp_path, name, value, message):
    bad = repack(good, tmp_path / "bad.pinb", set_arrays={name: value})
    with pytest.raises(BundleError, match=message):
        read_bundle(bad)


def test_the_writer_refuses_what_the_reader_would(tmp_path):
    doc = _without(manifest(), ("search",))
    with pytest.raises(ValueError, match="search: missing required section"):
        write_bundle(tmp_path / "a.pinb", doc, arrays())
    partial = arrays()
    del partial["tmpl_refine"]
    with pytest.raises(ValueError, match="missing array 'tmpl_refine'"):
        write_bundle(tmp_path / "a.pinb", manifest(), partial)
    assert not (tmp_path / "a.pinb").exists()


def test_verify_refuses_a_bundle_without_its_search_section_in_one_line(good, tmp_path, capsys):
    bad = repack(good, tmp_path / "nosearch.pinb", manifest_doc=_without(manifest(), ("search",)))
    assert main(["bundle", "verify", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert err.startswith("pinspect: error: ") and "manifest.yaml: search: missing required section" in err
    assert main(["bundle", "verify", str(good)]) == 0
