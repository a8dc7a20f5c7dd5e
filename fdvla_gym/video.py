"""Episode videos: both cameras side by side with the F/T trace drawn beside them (MP4).

:class:`VideoRecorder` is a :mod:`fdvla_gym.rollout` subscriber that writes one episode's video.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from fdvla_gym.rollout import EpisodeResult, Subscriber, Transition
from fdvla_gym.spec import CONTROL_HZ

TRACE_COLOURS = np.array([[230, 60, 60], [60, 180, 60], [60, 90, 230]], dtype=np.uint8)  # fx fy fz


def _trace_panel(
    forces: np.ndarray, upto: int, height: int, width: int, force_range: float
) -> np.ndarray:
    """(height, width, 3) uint8 plot of fx, fy, fz up to frame ``upto`` (white background)."""
    panel = np.full((height, width, 3), 255, dtype=np.uint8)
    panel[height // 2, :] = 200  # zero line
    total = max(len(forces), 2)
    xs = np.linspace(0, width - 1, total).astype(int)
    for axis in range(3):
        values = np.clip(forces[: upto + 1, axis] / force_range, -1, 1)
        ys = ((1 - values) * 0.5 * (height - 1)).astype(int)
        for i in range(1, len(ys)):
            lo, hi = sorted((ys[i - 1], ys[i]))
            panel[lo : hi + 1, xs[i - 1] : xs[i] + 1] = TRACE_COLOURS[axis]
        if len(ys) == 1:
            panel[ys[0], xs[0]] = TRACE_COLOURS[axis]
    return panel


def compose_frames(
    frames: Sequence[tuple[np.ndarray, np.ndarray]],
    forces: np.ndarray,
    force_range: float | None = None,
) -> list[np.ndarray]:
    """One (H, 3W, 3) image per step: main camera | wrist camera | F/T trace so far."""
    if len(frames) == 0:
        raise ValueError("no frames to compose")
    forces = np.asarray(forces, dtype=float).reshape(len(frames), -1)[:, :3]
    force_range = force_range or max(float(np.abs(forces).max()) * 1.1, 1.0)
    height, width = frames[0][0].shape[:2]
    out = []
    for i, (main, wrist) in enumerate(frames):
        out.append(
            np.concatenate(
                [main, wrist, _trace_panel(forces, i, height, width, force_range)], axis=1
            )
        )
    return out


def write_episode_video(
    path: str | Path, frames, forces: np.ndarray, fps: int = CONTROL_HZ
) -> Path:
    """Write the composed frames as an H.264 MP4 (imageio-ffmpeg)."""
    import imageio.v2 as imageio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    images = compose_frames(frames, forces)
    # H.264 wants even sizes; macro_block_size=1 keeps our exact size
    with imageio.get_writer(
        str(path), fps=fps, codec="libx264", macro_block_size=1, quality=7
    ) as writer:
        for image in images:
            writer.append_data(image)
    return path


class VideoRecorder(Subscriber):
    """Records the episode's frames after every step (both cameras and the true contact force
    of the step's last physics tick) and writes them to ``path`` when the episode ends.

    The env must give camera images (``obs_mode`` rgb / rgbd / pointcloud) and
    ``info["force_true"]``.
    """

    def __init__(self, path: str | Path, fps: int = CONTROL_HZ) -> None:
        self.path = Path(path)
        self.fps = fps
        self.frames: list[tuple[np.ndarray, np.ndarray]] = []
        self.forces: list[np.ndarray] = []

    def on_step(self, transition: Transition) -> None:
        images = transition.next_obs["images"]
        self.frames.append((images["main"], images["wrist"]))
        self.forces.append(np.asarray(transition.next_info["force_true"][-1], dtype=float))

    def on_episode_end(self, result: EpisodeResult) -> None:
        write_episode_video(self.path, self.frames, np.asarray(self.forces), fps=self.fps)
