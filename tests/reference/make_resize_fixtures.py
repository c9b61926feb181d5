#!/usr/bin/env python3
"""Reference fixtures for openpi's resize-with-pad, from openpi-client's own
`image_tools.resize_with_pad` (PIL's bilinear filter), for the test beside
src/model/input/resize.rs.

    python3 -m venv .venv-openpi
    .venv-openpi/bin/pip install openpi-client
    .venv-openpi/bin/python tests/reference/make_resize_fixtures.py

For each case it draws a synthetic RGB8 frame (smooth gradients, flat shapes with hard
edges, a one-pixel checkerboard and a block of noise, so both the filter's smoothing and
its antialiasing show), resizes it to the square target with openpi-client and writes
the frame and the result as PNG (lossless) into tests/fixtures/openpi_resize/. Every
input pixel is at least 8 in each channel, so the black padding is unambiguous:
cases.json records, per case, the box the resized content occupies in openpi's output,
read off the output itself, next to the package versions that made it.

The cases cover down- and upscaling, wide and tall frames, odd sizes, a frame that
only needs padding, a single-row frame (one filter pass), and a longest side that
openpi's float truncation shortens by one pixel (144 -> 223, not 224).

Pillow 13 changed one thing these fixtures see: when the height shrinks by more than
twice as many pixels as the width (here, frames more than twice as tall as wide), it
runs the vertical pass before the horizontal one, and the 8-bit intermediate makes
that visible (off by one level on some pixels). Pillow 12 and earlier always ran the
horizontal pass first. The fixtures follow the Pillow they were made with (cases.json
records it).

Re-running reproduces the files bit for bit (the frames are seeded; PIL's 8-bit resize
is integer arithmetic after double-precision coefficients).
"""

from __future__ import annotations

import importlib.metadata
import json
import pathlib

import numpy as np
from openpi_client import image_tools
from PIL import Image

OUT = pathlib.Path(__file__).resolve().parents[1] / "fixtures" / "openpi_resize"

# (height, width, target): the model's square is target x target.
CASES = [
    (256, 340, 224),  # downscale by 1.52; 168 rows (rounding would give 169)
    (150, 150, 112),  # square downscale by 1.34
    (108, 144, 224),  # upscale; the longest side comes out 223 (float truncation)
    (50, 120, 224),  # wide upscale
    (45, 77, 32),  # odd sizes, downscale by 2.4
    (101, 33, 48),  # tall, odd, downscale by 2.1 (the filter widens); vertical pass first
    (240, 100, 224),  # more than twice as tall as wide: Pillow 13 filters vertically first
    (200, 150, 24),  # strong downscale by 8.3
    (7, 5, 16),  # tiny tall upscale
    (1, 150, 224),  # one row: only the horizontal pass changes anything
    (33, 224, 224),  # already 224 wide: padding only, no filtering
]

LOW = 8  # every input channel is at least this, so content is never mistaken for padding


def frame(h: int, w: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    fy, fx = y / max(h - 1, 1), x / max(w - 1, 1)
    img = np.stack(
        [
            255 * fx,
            255 * fy,
            127.5 + 127.5 * np.sin(2 * np.pi * (2 * fx + 3 * fy)),
        ],
        axis=-1,
    )
    # Flat shapes with hard edges at fractional positions.
    img[(fy > 0.15) & (fy < 0.45) & (fx > 0.1) & (fx < 0.35)] = (250, 30, 20)
    disc = (fy - 0.65) ** 2 + (fx - 0.7) ** 2 < 0.04
    img[disc] = (20, 40, 240)
    # A one-pixel checkerboard: aliases badly without the widened filter.
    checker = (fy > 0.55) & (fy < 0.9) & (fx > 0.05) & (fx < 0.4)
    img[checker] = np.where(((y + x) % 2 == 0)[checker, None], 255, 0)
    # A block of noise.
    noise = (fy > 0.05) & (fy < 0.3) & (fx > 0.6) & (fx < 0.95)
    img[noise] = rng.integers(0, 256, (int(noise.sum()), 3))
    return np.clip(np.rint(img), LOW, 255).astype(np.uint8)


def content_box(out: np.ndarray) -> list[int]:
    """[top, left, height, width] of the non-black pixels, which must form a rectangle."""
    mask = out.max(axis=-1) > 0
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    top, left = int(rows[0]), int(cols[0])
    height, width = int(rows[-1]) - top + 1, int(cols[-1]) - left + 1
    box = np.zeros_like(mask)
    box[top : top + height, left : left + width] = True
    assert (mask == box).all(), "the content is not a rectangle"
    return [top, left, height, width]


def main() -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    for f in OUT.iterdir():
        f.unlink()
    cases = []
    for i, (h, w, target) in enumerate(CASES):
        img = frame(h, w, seed=i)
        assert img.min() >= LOW
        out = image_tools.resize_with_pad(img, target, target)
        assert out.shape == (target, target, 3) and out.dtype == np.uint8
        name = f"{h}x{w}_to_{target}"
        Image.fromarray(img).save(OUT / f"{name}.in.png", optimize=True)
        Image.fromarray(out).save(OUT / f"{name}.out.png", optimize=True)
        box = content_box(out)
        cases.append({"name": name, "height": h, "width": w, "target": target, "content": box})
        print(f"{name}: content {box[2]}x{box[3]} at ({box[0]}, {box[1]})")
    made_with = {p: importlib.metadata.version(p) for p in ("openpi-client", "pillow", "numpy")}
    # One case a line, so a regenerated file diffs case by case.
    lines = ",\n  ".join(json.dumps(c) for c in cases)
    text = f'{{\n "made_with": {json.dumps(made_with)},\n "cases": [\n  {lines}\n ]\n}}\n'
    json.loads(text)
    (OUT / "cases.json").write_text(text)
    total = sum(f.stat().st_size for f in OUT.iterdir())
    print(f"{len(cases)} cases, {total / 1024:.0f} KiB in {OUT}")


if __name__ == "__main__":
    main()
