"""Visual generalisation (paper, "Model Generalization"): backgrounds and lighting.

``default``              the training look: grey table, pale wall, white light.
``novel_background``     table and wall colours/textures never used in training.
``visual_perturbation``  coloured light, another light direction, brightness and contrast shifts.

Appearance draws from its own random stream, so the task state of a seed is identical in every
mode and only the pixels change.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fdvla_gym.spec import APPEARANCE_MODES

DEFAULT_TABLE = (0.62, 0.6, 0.57, 1.0)
DEFAULT_WALL = (0.85, 0.87, 0.9, 1.0)
DEFAULT_FLOOR = (0.45, 0.45, 0.47, 1.0)
# Training never sees these hues (default colours are near-grey).
NOVEL_PALETTE = (
    (0.55, 0.35, 0.2, 1.0),
    (0.2, 0.45, 0.3, 1.0),
    (0.25, 0.3, 0.6, 1.0),
    (0.6, 0.25, 0.45, 1.0),
    (0.7, 0.6, 0.2, 1.0),
)
NOVEL_TEXTURES = ("texture_wood.png", "texture_checker.png")


@dataclass
class Look:
    table_rgba: tuple = DEFAULT_TABLE
    wall_rgba: tuple = DEFAULT_WALL
    floor_rgba: tuple = DEFAULT_FLOOR
    table_texture: str | None = None
    light_direction: tuple = (0.4, -0.6, 1.0)
    light_color: tuple = (1.0, 1.0, 1.0)
    ambient: float = 0.6
    diffuse: float = 0.5
    brightness: float = 0.0  # added to pixel values in [0, 1]
    contrast: float = 1.0  # scales pixel values around 0.5
    extras: dict = field(default_factory=dict)


def sample_look(mode: str, rng: np.random.Generator) -> Look:
    """Draw the look of one episode."""
    if mode not in APPEARANCE_MODES:
        raise ValueError(f"appearance must be one of {APPEARANCE_MODES}, got {mode!r}")
    if mode == "default":
        return Look()
    if mode == "novel_background":
        i, j = rng.choice(len(NOVEL_PALETTE), size=2, replace=False)
        return Look(
            table_rgba=NOVEL_PALETTE[i],
            wall_rgba=NOVEL_PALETTE[j],
            floor_rgba=tuple(np.clip(np.array(NOVEL_PALETTE[j]) * 0.6, 0, 1)),
            table_texture=NOVEL_TEXTURES[int(rng.integers(len(NOVEL_TEXTURES)))],
        )
    hue = rng.uniform(0.35, 1.0, size=3)
    hue[rng.integers(3)] = 1.0
    theta = rng.uniform(0, 2 * np.pi)
    return Look(
        light_direction=(float(np.cos(theta)), float(np.sin(theta)), float(rng.uniform(0.3, 1.2))),
        light_color=tuple(float(c) for c in hue),
        ambient=float(rng.uniform(0.35, 0.8)),
        diffuse=float(rng.uniform(0.3, 0.8)),
        brightness=float(rng.uniform(-0.15, 0.15)),
        contrast=float(rng.uniform(0.7, 1.3)),
    )


def apply_photometric(rgb: np.ndarray, look: Look) -> np.ndarray:
    """Brightness/contrast shift of an (H, W, 3) uint8 image (identity for the default look)."""
    if look.brightness == 0.0 and look.contrast == 1.0:
        return rgb
    img = rgb.astype(np.float32) / 255.0
    img = (img - 0.5) * look.contrast + 0.5 + look.brightness
    return (np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
