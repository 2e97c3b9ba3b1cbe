"""Training the pin/body network and exporting it to ONNX (needs the ``train`` extra: torch).

One step: a batch of clouds, each from a KiCad training model (libraries drawn
uniformly, then a model) or, with probability ``procedural_fraction``, from a
fresh random procedural part (long and bent leads); each turned by a random
angle about z, randomly mirrored in x, scaled by 0.85..1.15 and jittered;
class-weighted cross entropy; AdamW with a warm-up and cosine learning rate
over ``max(step / steps, time / max_minutes)``, so a run cut by the time limit
still anneals.  Every
``validate_every`` steps the point accuracy on fixed validation clouds (every
10th KiCad training model, never the test split) picks the checkpoint that is
exported.

Run: ``pinspect-setup train`` (or ``python -m setup_tools.segmentation.train``), after
``pinspect-setup dataset``.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from setup_tools.segmentation import CACHE_DIR, DEFAULT_MODEL, SPLIT_FILE
from setup_tools.segmentation.dataset import (
    kicad_model,
    load_split,
    procedural_model,
    random_procedural_part,
    split_models,
)
from setup_tools.segmentation.network import PinSegmenter
from setup_tools.segmentation.sampling import SCALE_MM, K, network_input

log = logging.getLogger(__name__)
OPSET = 17


@dataclass(frozen=True)
class TrainConfig:
    steps: int = 3600
    batch: int = 8
    points: int = 2048
    k: int = K
    lr: float = 2e-3
    weight_decay: float = 1e-4
    pin_weight: float = 2.0
    procedural_fraction: float = 0.3
    width: int = 64
    layers: int = 4
    validate_every: int = 200
    seed: int = 0
    max_minutes: float = 70.0
    init: str = ""  # a state-dict checkpoint (.pt) to start from: continue a run cut short by its time limit
    threads: int = 2


def augment(points_mm: np.ndarray, normals: np.ndarray, rng: np.random.Generator):
    """A random turn about z, mirror in x, scale 0.85..1.15 and 0.02 mm jitter (the board plane stays z = 0)."""
    a = rng.uniform(0, 2 * np.pi)
    r = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    if rng.random() < 0.5:
        r = r @ np.diag([-1.0, 1.0, 1.0])
    s = rng.uniform(0.85, 1.15)
    return (points_mm @ r.T) * s + rng.normal(0.0, 0.02, points_mm.shape), normals @ r.T


def make_batch(models: list, count: int, rng: np.random.Generator, config: TrainConfig):
    """(features (B, N, 6), neighbours (B, N, k), labels (B, N)) torch tensors for ``models``."""
    feats, nbrs, labels = [], [], []
    for model in models:
        points, normals, instance, _ = model.sample(count, rng=rng)
        points, normals = augment(points, normals, rng)
        f, n = network_input(points, normals, k=config.k)
        feats.append(f)
        nbrs.append(n)
        labels.append(instance > 0)
    return (torch.from_numpy(np.stack(feats)), torch.from_numpy(np.stack(nbrs)),
            torch.from_numpy(np.stack(labels).astype(np.int64)))


def train(
    *, config: TrainConfig, kicad: list, validation: list, out_onnx: Path, work_dir: Path, show_log: bool = True
) -> dict:
    """Train on ``kicad`` LabelledModels plus random procedural parts; export the best checkpoint.

    ``validation``: LabelledModels sampled once (seeded) for checkpoint selection.
    ``work_dir`` receives ``train.log`` (one JSON line per report), ``last.pt`` and ``best.pt``.
    Returns a summary (steps, seconds, best validation accuracy, config).
    """
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    work_dir.mkdir(parents=True, exist_ok=True)
    by_library: dict = {}
    for model in kicad:
        by_library.setdefault(model.source, []).append(model)
    libraries = sorted(by_library)
    val_batches = [make_batch([m], config.points, np.random.default_rng(i), config) for i, m in enumerate(validation)]

    net = PinSegmenter(width=config.width, layers=config.layers)
    if config.init:
        net.load_state_dict(torch.load(config.init))
    opt = torch.optim.AdamW(net.parameters(), lr=learning_rate(0.0, config.lr), weight_decay=config.weight_decay)
    loss_fn = torch.nn.CrossEntropyLoss(weight=torch.tensor([1.0, config.pin_weight]))
    started = time.perf_counter()
    best, step, running = -1.0, 0, []
    def report(record: dict) -> None:
        with (work_dir / "train.log").open("a") as log_file:
            log_file.write(json.dumps(record) + "\n")
        if show_log:
            log.info("%s", record)

    for step in range(1, config.steps + 1):
        chosen = []
        for _ in range(config.batch):
            if not libraries or rng.random() < config.procedural_fraction:
                chosen.append(procedural_model(random_procedural_part(rng)))
            else:
                pool = by_library[libraries[rng.integers(len(libraries))]]
                chosen.append(pool[rng.integers(len(pool))])
        feats, nbrs, labels = make_batch(chosen, config.points, rng, config)
        net.train()
        loss = loss_fn(net(feats, nbrs).reshape(-1, 2), labels.reshape(-1))
        opt.zero_grad()
        loss.backward()
        opt.step()
        running.append(loss.item())
        elapsed = time.perf_counter() - started
        progress = max(step / config.steps, elapsed / (60 * config.max_minutes))
        for group in opt.param_groups:
            group["lr"] = learning_rate(progress, config.lr)
        last = progress >= 1.0
        if step % config.validate_every == 0 or last:
            accuracy = validate(net, val_batches)
            record = {"step": step, "seconds": round(elapsed, 1), "loss": round(float(np.mean(running)), 5),
                      "lr": opt.param_groups[0]["lr"], "val_accuracy": accuracy}
            running = []
            torch.save(net.state_dict(), work_dir / "last.pt")
            if accuracy is None or accuracy > best:
                best = -1.0 if accuracy is None else accuracy
                torch.save(net.state_dict(), work_dir / "best.pt")
                record["best"] = True
            report(record)
        if last:
            break
    net.load_state_dict(torch.load(work_dir / "best.pt"))
    export_onnx(net, out_onnx, config=config)
    summary = {"steps": step, "seconds": round(time.perf_counter() - started, 1), "best_val_accuracy": best,
               "onnx": str(out_onnx), "config": asdict(config),
               "kicad_train_models": len(kicad), "validation_models": len(validation)}
    report({"summary": summary})
    return summary


def learning_rate(progress: float, peak: float) -> float:
    """Linear warm-up over the first 3 %, then cosine to zero at progress 1."""
    if progress < 0.03:
        return peak * max(progress / 0.03, 0.02)
    return 0.5 * peak * (1.0 + np.cos(np.pi * min((progress - 0.03) / 0.97, 1.0)))


@torch.no_grad()
def validate(net: PinSegmenter, batches: list) -> float | None:
    """Point accuracy over the validation batches (None without any)."""
    if not batches:
        return None
    net.eval()
    correct = total = 0
    for feats, nbrs, labels in batches:
        pred = net(feats, nbrs).argmax(dim=2)
        correct += int((pred == labels).sum())
        total += labels.numel()
    return round(correct / total, 5)


def export_onnx(net: PinSegmenter, path: Path, *, config: TrainConfig) -> Path:
    """The network in eval mode as ONNX (opset 17): inputs features (B, N, 6) float32 and neighbours
    (B, N, k) int64, output logits (B, N, 2); B and N dynamic; k, SCALE_MM and the training point
    count stored as metadata."""
    import onnx

    net.eval()
    n = min(config.points, 512)
    feats = torch.randn(1, n, 6)
    nbrs = torch.randint(0, n, (1, n, config.k))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # The TorchScript exporter (deprecated in favour of torch.export, which needs onnxscript) handles the
    # dynamic batch and point count of this net; it and its internals warn that they are deprecated.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(
            net, (feats, nbrs), str(path), input_names=["features", "neighbours"], output_names=["logits"],
            dynamic_axes={"features": {0: "batch", 1: "points"}, "neighbours": {0: "batch", 1: "points"},
                          "logits": {0: "batch", 1: "points"}},
            opset_version=OPSET, dynamo=False,
        )
    model = onnx.load(str(path))
    for key, value in {"k": config.k, "scale_mm": SCALE_MM, "points": config.points}.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, str(value)
    onnx.save(model, str(path))
    return path


def load_training_models(split: dict, *, cache_dir: Path = CACHE_DIR) -> tuple[list, list]:
    """(training models, validation models): the split's labelled train models, every 10th for validation."""
    models = [kicad_model(lib, path, cache_dir=cache_dir) for lib, path in split_models(split, "train")]
    models = [m for m in models if m.labelled]
    validation = models[::10]
    return [m for i, m in enumerate(models) if i % 10], validation


def run_training(*, config: TrainConfig, split_path: Path = SPLIT_FILE, cache_dir: Path = CACHE_DIR,
                 out: Path = DEFAULT_MODEL) -> dict:
    """Train on the split's cached models (``pinspect-setup dataset`` first); the summary."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    torch.set_num_threads(config.threads)
    kicad, validation = load_training_models(load_split(split_path), cache_dir=cache_dir)
    return train(config=config, kicad=kicad, validation=validation, out_onnx=Path(out),
                 work_dir=Path(cache_dir) / "training")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m setup_tools.segmentation.train", description=__doc__.split("\n")[0])
    defaults = TrainConfig()
    for name, value in asdict(defaults).items():
        parser.add_argument(f"--{name.replace('_', '-')}", type=type(value), default=value)
    parser.add_argument("--split", type=Path, default=SPLIT_FILE)
    parser.add_argument("--cache-dir", type=Path, default=CACHE_DIR)
    parser.add_argument("--out", type=Path, default=DEFAULT_MODEL)
    args = parser.parse_args(argv)
    config = TrainConfig(**{name: getattr(args, name) for name in asdict(defaults)})
    print(json.dumps(run_training(config=config, split_path=args.split, cache_dir=args.cache_dir, out=args.out)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
