"""Sub-pixel edge measurement along given normals, shared by template building and the device.

Model points are located on rendered templates with exactly the detector the
device uses on camera frames, so whatever bias the detector has cancels
between model and measurement.
"""

from __future__ import annotations

import cv2
import numpy as np

PROFILE_STEP_PX = 0.5


def edge_offsets(
    image: np.ndarray,
    points_uv: np.ndarray,
    normals_uv: np.ndarray,
    *,
    search_px: float,
    polarity: np.ndarray | None = None,
    min_strength: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Distance along each normal to the strongest edge within +-search_px.

    image : (H, W) float32, smoothed grey image
    points_uv : (N, 2) float64 pixels (u, v)
    normals_uv : (N, 2) unit vectors; the edge is searched at p + t * n
    polarity : (N,) +1 / -1 = the expected sign of dI/dt (dark -> bright along n), or None (either)
    Returns (t (N,) float64 offsets in px, NaN where no edge; strength (N,) |dI/dt| per px).
    """
    t, deriv = _profile_derivatives(image, points_uv, normals_uv, search_px)
    signed = deriv if polarity is None else deriv * polarity[:, None]
    return _strongest(t, np.abs(signed) if polarity is None else signed, min_strength)


def edge_offsets_both(
    image: np.ndarray, points_uv: np.ndarray, normals_uv: np.ndarray, *, search_px: float, min_strength: float = 0.0,
) -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """``edge_offsets`` for polarity +1 and for -1 from one sampling of the profiles: ((t, strength) of
    the strongest dark -> bright edge along n, the same for bright -> dark)."""
    t, deriv = _profile_derivatives(image, points_uv, normals_uv, search_px)
    return _strongest(t, deriv, min_strength), _strongest(t, -deriv, min_strength)


def _profile_derivatives(image, points_uv, normals_uv, search_px: float) -> tuple[np.ndarray, np.ndarray]:
    """(sample offsets t (S,), dI/dt (N, S - 2) at t[1:-1]) of the profiles along the normals."""
    n_steps = int(round(search_px / PROFILE_STEP_PX))
    t = np.arange(-n_steps - 1, n_steps + 2, dtype=np.float64) * PROFILE_STEP_PX  # one extra sample per side
    pts = points_uv[:, None, :] + t[None, :, None] * normals_uv[:, None, :]
    # cubic: a bilinear profile is piecewise linear, its derivative flat between pixel centres (biased peaks)
    prof = cv2.remap(image, pts[..., 0].astype(np.float32), pts[..., 1].astype(np.float32), cv2.INTER_CUBIC,
                     borderMode=cv2.BORDER_REPLICATE)
    return t, (prof[:, 2:] - prof[:, :-2]) / (2 * PROFILE_STEP_PX)


def _strongest(t: np.ndarray, score: np.ndarray, min_strength: float,
               weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel offset of each row's largest ``score`` (NaN where none above ``min_strength``), and it.

    With ``weights`` (S - 2,) the sample taken is the one where ``score * weights`` peaks, and the
    sub-pixel centre is sought within that sample from the unweighted score: an edge whose own peak
    lies further out reads nearer by up to the weights' lean (``kernels.NEAREST_REACH``)."""
    k = np.argmax(score if weights is None else score * weights, axis=1)
    rows = np.arange(len(k))
    peak = score[rows, k]
    # the derivative of a blurred step is Gaussian: a parabola through the logarithms of the peak and
    # its neighbours finds its centre without the phase bias a plain parabola has (peaks on the border
    # of the search are not trusted)
    inner = (k > 0) & (k < score.shape[1] - 1)
    kc = np.clip(k, 1, score.shape[1] - 2)
    tiny = 1e-6
    a, b, c = (np.log(np.maximum(score[rows, kc + d], tiny)) for d in (-1, 0, 1))
    denom = a - 2 * b + c
    frac = np.where(np.abs(denom) > 1e-12, 0.5 * (a - c) / np.where(np.abs(denom) > 1e-12, denom, 1.0), 0.0)
    offset = t[1:-1][kc] + np.clip(frac, -0.5, 0.5) * PROFILE_STEP_PX
    ok = inner & (peak > min_strength)
    return np.where(ok, offset, np.nan), np.abs(peak)


def smoothed(image: np.ndarray, *, sigma_px: float = 1.0) -> np.ndarray:
    """float32 copy of ``image`` smoothed with a Gaussian (noise suppression before profiles)."""
    img = image.astype(np.float32, copy=False)
    return cv2.GaussianBlur(img, (0, 0), sigma_px) if sigma_px > 0 else img.copy()
