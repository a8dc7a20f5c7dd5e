"""Cameras for real robots: a small interface, an OpenCV implementation and a fake for tests.

``camera.read()`` returns one ``(size, size, 3)`` uint8 RGB frame (centre-cropped to a square and
resized to the env's image size, so a policy sees what it saw in simulation).
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np

from fdvla_gym import spec


class Camera(Protocol):
    def read(self) -> np.ndarray: ...
    def close(self) -> None: ...


class OpenCVCamera:
    """A V4L2 / USB camera (or a video file) through OpenCV; ``cv2`` is imported on first use.

    Args: ``source`` (device index or path), ``size`` (square output side).
    """

    def __init__(self, source: int | str = 0, size: int = spec.DEFAULT_IMAGE_SIZE) -> None:
        self.source, self.size = source, int(size)
        self._cap: Any = None

    def _open(self) -> Any:
        try:
            import cv2
        except ImportError as err:
            raise ImportError(
                "OpenCVCamera needs OpenCV: pip install opencv-python-headless"
            ) from err
        cap = cv2.VideoCapture(self.source)
        if not cap.isOpened():
            raise OSError(f"cannot open camera {self.source!r}")
        self._cv2, self._cap = cv2, cap
        return cap

    def read(self) -> np.ndarray:
        cap = self._cap or self._open()
        ok, frame = cap.read()
        if not ok or frame is None:
            raise OSError(f"camera {self.source!r} returned no frame")
        h, w = frame.shape[:2]
        side = min(h, w)
        top, left = (h - side) // 2, (w - side) // 2
        square = frame[top : top + side, left : left + side]
        resized = self._cv2.resize(
            square, (self.size, self.size), interpolation=self._cv2.INTER_AREA
        )
        return np.ascontiguousarray(resized[:, :, ::-1])  # BGR -> RGB

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None


class FakeCamera:
    """Deterministic frames (a gradient whose value encodes the frame number); ``drop_every=k``
    repeats the previous frame every k-th read, like a camera that missed a frame."""

    def __init__(self, size: int = spec.DEFAULT_IMAGE_SIZE, drop_every: int = 0) -> None:
        self.size, self.drop_every = int(size), int(drop_every)
        self.reads = 0
        self.frames = 0
        self._last: np.ndarray | None = None
        self.closed = False

    def read(self) -> np.ndarray:
        self.reads += 1
        if self._last is not None and self.drop_every and self.reads % self.drop_every == 0:
            return self._last
        self.frames += 1
        ramp = np.linspace(0, 255, self.size, dtype=np.float32)
        img = np.empty((self.size, self.size, 3), np.uint8)
        img[..., 0] = ramp[None, :]
        img[..., 1] = ramp[:, None]
        img[..., 2] = self.frames % 256
        self._last = img
        return img

    def close(self) -> None:
        self.closed = True
