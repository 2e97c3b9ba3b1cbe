"""Grey levels of a camera frame on one scale: 8-bit levels, whether the sensor gives 8 or 16 bits.

A 16-bit frame maps to 8-bit levels by dividing by 257 (65535 -> 255), in float for measurement
and rounded for pictures, so what the matcher measures and what a person sees agree.
"""

from __future__ import annotations

import numpy as np

_PER_16BIT_LEVEL = np.float32(1 / 257)


def levels8(region: np.ndarray) -> np.ndarray:
    """float32 copy of a (H, W) uint8 or uint16 ``region`` on the 8-bit scale (0..255)."""
    out = region.astype(np.float32)
    if region.dtype == np.uint16:
        out *= _PER_16BIT_LEVEL
    return out


def grey8(frame: np.ndarray) -> np.ndarray:
    """uint8 copy (or the frame itself, if already uint8) of a grey or colour frame, 16-bit scaled."""
    if frame.dtype == np.uint8:
        return frame
    if frame.dtype == np.uint16:
        return (levels8(frame) + 0.5).astype(np.uint8)
    raise ValueError(f"frame must be uint8 or uint16, got {frame.dtype}")
