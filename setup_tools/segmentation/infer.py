"""The trained pin network through onnxruntime (no torch): per-point pin probability."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np

from service.core.errors import UserError
from setup_tools.segmentation import DEFAULT_MODEL
from setup_tools.segmentation.sampling import network_input


class PinNet:
    """An ONNX pin/body network: ``features`` (B, N, 6) + ``neighbours`` (B, N, k) -> logits (B, N, 2)."""

    def __init__(self, path: str | Path = DEFAULT_MODEL, *, threads: int = 2):
        import onnxruntime as ort

        path = Path(path)
        if not path.is_file():
            raise UserError(f"{path}: no such ONNX model (train one with 'pinspect-setup train')")
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        options.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own exception types for a bad file
            raise UserError(f"{path}: not a loadable ONNX model ({type(exc).__name__})") from None
        meta = self.session.get_modelmeta().custom_metadata_map
        self.path = path
        self.k = int(meta.get("k", 16))
        self.points = int(meta.get("points", 2048))

    def pin_probability(self, points_mm: np.ndarray, normals: np.ndarray, *, turns_rad=(0.0,)) -> np.ndarray:
        """(N,) pin probability per point (object frame, mm), averaged over the clouds turned about z
        by each of ``turns_rad`` (test-time augmentation; the net was trained on such turns)."""
        feats, nbrs = [], []
        for a in turns_rad:
            c, s = np.cos(a), np.sin(a)
            r = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
            f, n = network_input(points_mm @ r.T, normals @ r.T, k=self.k)
            feats.append(f)
            nbrs.append(n)
        logits = self.session.run(None, {"features": np.stack(feats), "neighbours": np.stack(nbrs)})[0]
        z = logits - logits.max(axis=2, keepdims=True)
        p = np.exp(z)
        return (p[..., 1] / p.sum(axis=2)).mean(axis=0)


@lru_cache(maxsize=4)
def load_net(path: str | Path = DEFAULT_MODEL) -> PinNet:
    """A cached PinNet per model file (a session costs ~0.1 s to open)."""
    return PinNet(path)
