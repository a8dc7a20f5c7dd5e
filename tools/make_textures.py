"""Generate the small procedural textures used by the ``novel_background`` appearance mode."""

from pathlib import Path

import numpy as np
from PIL import Image


def main() -> None:
    out = Path(__file__).resolve().parents[1] / "fdvla_gym" / "urdf"
    size = 64
    y, x = np.mgrid[0:size, 0:size]
    # wood-like stripes
    rings = 0.5 + 0.5 * np.sin((x * 0.35 + 3.0 * np.sin(y * 0.15)) * 1.3)
    wood = np.stack([150 + 70 * rings, 90 + 50 * rings, 40 + 25 * rings], axis=-1).astype(np.uint8)
    Image.fromarray(wood).save(out / "texture_wood.png")
    # two-tone checker
    checker = ((x // 8 + y // 8) % 2).astype(np.float32)
    rgb = np.stack([60 + 150 * checker, 120 + 40 * checker, 170 - 100 * checker], axis=-1).astype(
        np.uint8
    )
    Image.fromarray(rgb).save(out / "texture_checker.png")


if __name__ == "__main__":
    main()
