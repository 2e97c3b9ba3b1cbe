"""Labelled training and test data: KiCad STEP models (the committed split) and procedural parts.

KiCad models come from the Debian package ``kicad-packages3d``
(``make kicad-models``), ``/usr/share/kicad/3dmodels/<library>.3dshapes/*.step``.
Only ``ALLOWED_LIBRARIES`` are ever trained, tuned or selected on; every other
library is reserved for independent evaluation.  ``split.json`` (committed,
next to this module) fixes which models of each allowed library are used - a
seeded random subsample per library, because loading every STEP file costs
hours here - and holds out a stratified share of them, by model, as the test
split.

Everything generated goes under ``.cache/segmentation/``: labelled meshes as
``.npz`` (vertices, faces, face_instance, cut_z; see ``labels``), fixed
labelled clouds for evaluation (points, normals, instance and face per point),
and the test models' vendor-like meshes (``vendor``; never trained on).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from service.core.errors import UserError
from setup_tools.cad.mesh import PLASTIC, UNLABELLED, PartMesh
from setup_tools.progress import progress
from setup_tools.segmentation import CACHE_DIR, SPLIT_FILE
from setup_tools.segmentation.labels import cad_pin_labels, point_instances, procedural_pin_labels
from setup_tools.segmentation.sampling import sample_surface

KICAD_ROOT = Path("/usr/share/kicad/3dmodels")
ALLOWED_LIBRARIES = (
    "LED_THT", "Connector_PinHeader_2.54mm", "Connector_PinHeader_2.00mm", "Connector_PinSocket_2.54mm",
    "Connector_Dsub", "Capacitor_THT", "Resistor_THT", "Diode_THT", "Package_DIP", "Package_TO_SOT_THT",
    "TerminalBlock_Phoenix", "Connector_Phoenix_MSTB", "Inductor_THT", "Crystal", "Connector_Molex",
)
EVAL_POINTS = 4096


@dataclass(frozen=True)
class LabelledModel:
    """A mesh (object frame, mm) with its pin labels (see ``labels``)."""

    name: str
    source: str  # 'kicad/<library>' or 'procedural'
    vertices_mm: np.ndarray  # (V, 3) float64
    faces: np.ndarray  # (F, 3) int64
    face_instance: np.ndarray  # (F,) int32, 0 body, k >= 1 pin instance (below cut_z)
    cut_z: float
    unexplained_mm2: float = 0.0  # > 0: geometry below the board the label rule cannot explain

    @property
    def labelled(self) -> bool:
        return self.unexplained_mm2 == 0.0

    @property
    def pin_count(self) -> int:
        return int(self.face_instance.max(initial=0))

    def sample(self, count: int, *, rng: np.random.Generator):
        """(points (N, 3) mm, normals (N, 3), instance (N,) int32, face (N,) int64) uniform over the surface."""
        points, normals, face = sample_surface(self.vertices_mm, self.faces, count, rng=rng)
        return points, normals, point_instances(self.face_instance, self.cut_z, face, points), face

    def part(self):
        """The bare mesh as an unlabelled PartMesh (what segmentation sees)."""
        n = len(self.faces)
        return PartMesh(self.name, self.vertices_mm, self.faces, np.full(n, UNLABELLED), np.full(n, PLASTIC))


def make_split(root: Path = KICAD_ROOT, *, per_library: int = 28, test_fraction: float = 0.2, seed: int = 0) -> dict:
    """A new split: per allowed library a seeded sample of ``per_library`` models, ``test_fraction`` of them held out."""
    rng = np.random.default_rng(seed)
    libraries = {}
    for lib in ALLOWED_LIBRARIES:
        names = sorted(p.name for p in (root / f"{lib}.3dshapes").glob("*.step"))
        if not names:
            raise UserError(f"{root}: no STEP models for {lib}; install them with 'make kicad-models'")
        chosen = sorted(rng.choice(names, size=min(per_library, len(names)), replace=False).tolist())
        test = sorted(rng.choice(chosen, size=max(1, math.ceil(test_fraction * len(chosen))), replace=False).tolist())
        libraries[lib] = {"available": len(names), "train": [n for n in chosen if n not in test], "test": test}
    return {"kicad_version": _kicad_version(root), "seed": seed, "per_library": per_library,
            "test_fraction": test_fraction, "libraries": libraries}


def load_split(path: Path = SPLIT_FILE) -> dict:
    """The split file, checked: only allowed libraries, train and test disjoint."""
    try:
        split = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise UserError(f"{path}: cannot read the split ({exc})") from None
    for lib, part in split.get("libraries", {}).items():
        if lib not in ALLOWED_LIBRARIES:
            raise UserError(f"{path}: library {lib} is reserved for independent evaluation, not for training")
        if set(part["train"]) & set(part["test"]):
            raise UserError(f"{path}: {lib} has models in both train and test")
    return split


def split_models(split: dict, subset: str, root: Path = KICAD_ROOT) -> list[tuple[str, Path]]:
    """[(library, STEP path)] of ``subset`` ('train' or 'test')."""
    return [(lib, root / f"{lib}.3dshapes" / name) for lib, part in split["libraries"].items() for name in part[subset]]


def kicad_model(library: str, path: Path, *, cache_dir: Path = CACHE_DIR) -> LabelledModel:
    """A KiCad STEP model loaded and labelled; the mesh and its solids are cached as .npz (labels are
    computed again on every load, so the cache survives a change of the label rule)."""
    cached = cache_dir / "meshes" / library / f"{path.stem}.npz"
    if cached.exists():
        d = np.load(cached)
        vertices, faces, groups = d["vertices_mm"], d["faces"], d["face_groups"]
    else:
        from setup_tools.cad.loading import read_cad

        if not path.exists():
            raise UserError(f"{path}: no such model; install the KiCad models with 'make kicad-models'")
        part = read_cad(path).part
        vertices, faces, groups = part.vertices_mm, part.faces, part.face_groups
        cached.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(cached, vertices_mm=vertices, faces=faces, face_groups=groups)
    mesh = PartMesh(path.stem, vertices, faces, np.full(len(faces), UNLABELLED), np.full(len(faces), PLASTIC),
                    face_groups=groups)
    face_instance, cut_z, unexplained = cad_pin_labels(mesh)
    return LabelledModel(path.stem, f"kicad/{library}", vertices, faces, face_instance, cut_z, unexplained)


def procedural_model(part) -> LabelledModel:
    """A procedural PartMesh (exact face labels) as a LabelledModel."""
    face_instance, cut_z = procedural_pin_labels(part)
    return LabelledModel(part.name, "procedural", part.vertices_mm, part.faces, face_instance, cut_z)


def random_procedural_part(rng: np.random.Generator):
    """A procedural part with random size, lead lengths and bent leads (training variety: long, bent leads)."""
    from setup_tools.parts import PART_NAMES, make_part
    from setup_tools.parts.bending import PinBend, bend_pins

    kind = rng.integers(len(PART_NAMES) + 2)
    if kind >= len(PART_NAMES):
        part = make_part(f"header_{rng.integers(1, 3)}x{rng.integers(1, 41)}")
    else:
        name = PART_NAMES[kind]
        options = {}
        if name in ("led5mm", "cap_radial"):
            options["lead_lengths_mm"] = tuple(rng.uniform(3.0, 30.0, 2))
        part = make_part(name, **options)
    bent = [p.index for p in part.pins if rng.random() < 0.3]
    bends = [PinBend(i, float(rng.uniform(0.0, 25.0)), float(rng.uniform(0.0, 360.0))) for i in bent]
    return bend_pins(part, bends).mesh if bends else part


def procedural_test_parts():
    """The fixed procedural test set: every sample part, headers 1x1..2x40, and bent variants."""
    from setup_tools.parts import PART_NAMES, make_part
    from setup_tools.parts.bending import PinBend, bend_pins

    parts = [make_part(n) for n in PART_NAMES]
    parts += [make_part(f"header_{r}x{c}") for r in (1, 2) for c in (1, 2, 3, 8, 20, 40)]
    for name in ("led5mm", "header_1x4", "header_2x5", "dsub9"):
        part = make_part(name)
        bent = bend_pins(part, [PinBend(p.index, 10.0 + 3.0 * p.index, 45.0 * p.index) for p in part.pins[::2]])
        parts.append(replace(bent.mesh, name=f"{name}_bent"))
    return parts


def build_dataset(split: dict, *, cache_dir: Path = CACHE_DIR, points: int = EVAL_POINTS, seed: int = 0,
                  workers: int = 2, show_progress: bool = True) -> dict:
    """Load and label every split model (cached meshes), write the fixed test clouds; a summary dict.

    Models whose labels are undefined (``LabelledModel.labelled`` False) are counted and skipped.

    Test clouds: ``cache_dir/clouds/<library>/<model>.npz`` (points_mm, normals, instance, face_index), one per test
    model and one per procedural test part (``clouds/procedural``), ``points`` each, seeded; and the vendor-like
    mesh of every test model with its cloud (``vendor``: ``cache_dir/vendor/<library>/<model>.npz``).
    """
    jobs = [(lib, p, "train") for lib, p in split_models(split, "train")]
    jobs += [(lib, p, "test") for lib, p in split_models(split, "test")]
    missing = [str(p) for _, p, _ in jobs if not p.exists()]
    if missing:
        raise UserError(f"{missing[0]}: missing ({len(missing)} split models); install them with 'make kicad-models'")
    started = time.perf_counter()
    stats = {"train": {}, "test": {}}
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(max_workers=workers) as pool:
        futures = [pool.submit(_load_one, lib, str(p), str(cache_dir)) for lib, p, _ in jobs]
        results = [f.result() for f in progress(futures, desc="KiCad models", enabled=show_progress)]
    rng = np.random.default_rng(seed)
    for (lib, path, subset), (faces, pins, labelled, seconds) in zip(jobs, results):
        entry = stats[subset].setdefault(lib, {"models": 0, "unlabelled": 0, "faces": 0, "pins": 0, "seconds": 0.0})
        entry["seconds"] = round(entry["seconds"] + seconds, 2)
        if not labelled:
            entry["unlabelled"] += 1
            continue
        entry["models"] += 1
        entry["faces"] += faces
        entry["pins"] += pins
        if subset == "test":
            _write_cloud(kicad_model(lib, path, cache_dir=cache_dir), cache_dir / "clouds" / lib, points, rng)
    from setup_tools.segmentation.vendor import vendor_model

    tests = split_models(split, "test")
    vendor = [vendor_model(path, points=points, cache_dir=cache_dir, library=lib)
              for lib, path in progress(tests, desc="vendor-like meshes", enabled=show_progress)]
    procedural = procedural_test_parts()
    for part in procedural:
        _write_cloud(procedural_model(part), cache_dir / "clouds" / "procedural", points, rng)
    summary = {
        "cache_dir": str(cache_dir),
        "train_models": sum(e["models"] for e in stats["train"].values()),
        "test_models": sum(e["models"] for e in stats["test"].values()),
        "unlabelled_models": sum(e["unlabelled"] for s in stats.values() for e in s.values()),
        "procedural_test_parts": len(procedural),
        "vendor_test_models": sum(m.labelled for m in vendor),
        "load_seconds": round(sum(e["seconds"] for s in stats.values() for e in s.values()), 1),
        "wall_seconds": round(time.perf_counter() - started, 1),
        "libraries": stats,
    }
    (cache_dir / "dataset.json").write_text(json.dumps(summary, indent=1))
    return summary


def _load_one(library: str, path: str, cache_dir: str) -> tuple[int, int, bool, float]:
    """(faces, pins, labelled, load seconds) of one model, loading it into the cache (in a worker process)."""
    t = time.perf_counter()
    model = kicad_model(library, Path(path), cache_dir=Path(cache_dir))
    return len(model.faces), model.pin_count, model.labelled, time.perf_counter() - t


def _write_cloud(model: LabelledModel, folder: Path, points: int, rng: np.random.Generator) -> None:
    xyz, normals, instance, face = model.sample(points, rng=rng)
    folder.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(folder / f"{model.name}.npz", points_mm=xyz, normals=normals, instance=instance,
                        face_index=face)


def _kicad_version(root: Path) -> str:
    """The installed kicad-packages3d version (from dpkg), or 'unknown'."""
    status = Path("/var/lib/dpkg/status")
    if status.exists():
        for block in status.read_text(errors="replace").split("\n\n"):
            if block.startswith("Package: kicad-packages3d\n"):
                for line in block.splitlines():
                    if line.startswith("Version:"):
                        return line.split(":", 1)[1].strip()
    return "unknown"
