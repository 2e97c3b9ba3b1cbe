"""The camera interface every source implements (replay, folder, depthai).

A camera is used from one worker thread only (``service.daemon.worker``); its calls may
block.  Frames are grayscale numpy arrays (H, W), uint8 or uint16.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod

import numpy as np


class CameraError(Exception):
    """A grab that gave no usable frame; ``lost`` True: the camera is gone and must be reopened."""

    def __init__(self, message: str, *, lost: bool = True):
        super().__init__(message)
        self.lost = lost


class GrabTimeout(CameraError):
    """No frame exposed after the trigger arrived in time; the camera itself may be fine."""

    def __init__(self, message: str):
        super().__init__(message, lost=False)


class Camera(ABC):
    """One image source; ``open`` may be called again after ``close`` (reconnection)."""

    name: str = "camera"
    # (width, height) of the loaded recipe's camera, set by the daemon: a file source refuses an image
    # of another size from its header, before decoding it (None: no recipe, the contract's cap applies)
    frame_size: tuple[int, int] | None = None

    @abstractmethod
    def open(self) -> None:
        """Connect and configure; raises ``CameraError`` when the source is not available."""

    @abstractmethod
    def grab(self, *, after_ns: int, timeout_s: float) -> np.ndarray:
        """The next frame whose exposure started after ``after_ns`` (``time.monotonic_ns()`` clock).

        Raises ``GrabTimeout`` when no such frame arrives within ``timeout_s``,
        ``CameraError`` (``lost=False``) for one bad frame, (``lost=True``) when the
        camera is gone.
        """

    @abstractmethod
    def close(self) -> None:
        """Release the device; safe to call when not open."""

    def preview(self, *, timeout_s: float) -> np.ndarray:
        """A frame for the page's live view (asked only while no command runs): the camera's current
        picture.  File sources override it to show the frame the next trigger gets without using it up."""
        return self.grab(after_ns=time.monotonic_ns(), timeout_s=timeout_s)

    def prefetch(self) -> None:  # noqa: B027 - an optional hook, empty by design: a live camera has nothing to prepare
        """Prepare the next frame while this one is inspected (file sources decode ahead); may do nothing.

        Called on the camera's thread right after a grab; errors are ignored here
        (the next grab meets them again and reports them).
        """


def as_gray(image: np.ndarray, source: str) -> np.ndarray:
    """Check and convert a decoded frame to grayscale (H, W) uint8/uint16; raises ``CameraError(lost=False)``."""
    import cv2

    if image is None or not isinstance(image, np.ndarray) or image.size == 0:
        raise CameraError(f"{source}: cannot be decoded as an image", lost=False)
    if image.ndim == 3 and image.shape[2] in (3, 4):
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY if image.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    elif image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim != 2 or image.dtype not in (np.uint8, np.uint16):
        shape = "x".join(map(str, (image.shape[1::-1] if image.ndim >= 2 else image.shape))) + \
            (f"x{image.shape[2]} channels" if image.ndim == 3 else "")
        raise CameraError(f"{source}: frame must be 8/16-bit grey or colour, got {image.dtype} {shape} px", lost=False)
    return np.ascontiguousarray(image)
