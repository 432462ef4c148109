"""Raster helpers shared by the figures: small pure functions over (H, W, 3) uint8 RGB arrays.

Pixel convention (README): pixel (column i, row j) has centre (i + 0.5, j + 0.5), so a continuous (u, v)
falls in pixel (floor(u), floor(v)). Text is drawn with PIL's bundled font; nothing here imports torch
or matplotlib.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from segprep.atomic_file import atomic_path
from segprep.errors import write_error

__all__ = ["blend", "boundaries", "caption", "draw_dots", "legend_strip", "save_png", "tile",
           "upsample_grid", "write_figure"]


def write_figure(path: str | Path, write: Callable[[Path], None]) -> Path:
    """`write(tmp)` a PNG beside `path`, then rename it to `path` (segprep.atomic_file.atomic_path: a failed
    write leaves no partial figure and no temporary file; the error names `path`, segprep.errors.write_error).
    Returns the path."""
    path = Path(path)
    try:
        with atomic_path(path, durable=False, suffix=".png") as tmp:
            write(tmp)
    except OSError as e:
        raise write_error(path, e, "cannot write the figure") from None
    return path


def save_png(path: str | Path, image: np.ndarray) -> Path:
    """Write an (H, W, 3) uint8 array as PNG (write_figure). Returns the path."""
    from PIL import Image

    pil = Image.fromarray(np.ascontiguousarray(image, dtype=np.uint8))
    return write_figure(path, lambda tmp: pil.save(tmp, format="PNG"))


def boundaries(labels: np.ndarray, width: int = 1) -> np.ndarray:
    """(H, W) bool: pixels whose label differs from the pixel right of or below them, thickened to `width` px."""
    lab = np.asarray(labels)
    edge = np.zeros(lab.shape, dtype=bool)
    edge[:, :-1] |= lab[:, :-1] != lab[:, 1:]
    edge[:-1, :] |= lab[:-1, :] != lab[1:, :]
    if width > 1:
        import cv2

        edge = cv2.dilate(edge.astype(np.uint8), np.ones((width, width), np.uint8)) > 0
    return edge


def blend(image: np.ndarray, colors: np.ndarray, alpha: float, where: np.ndarray | None = None) -> np.ndarray:
    """(1 - alpha) image + alpha colors, only where `where` (H, W) is True (everywhere if None)."""
    img = np.asarray(image, dtype=np.float32)
    mix = (1.0 - alpha) * img + alpha * np.asarray(colors, dtype=np.float32)
    if where is not None:
        mix = np.where(np.asarray(where)[..., None], mix, img)
    return np.clip(np.round(mix), 0, 255).astype(np.uint8)


def draw_dots(image: np.ndarray, uv: np.ndarray, color, radius: int = 1, outline=None) -> np.ndarray:
    """Square dots of half-size `radius` px centred on the pixels (floor(u), floor(v)) of (N, 2) continuous
    coordinates; `color` is one RGB triple or (N, 3). With `outline`, a one-pixel darker ring first."""
    out = np.array(image, dtype=np.uint8, copy=True)
    h, w = out.shape[:2]
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    cols = np.floor(uv[:, 0]).astype(np.int64)
    rows = np.floor(uv[:, 1]).astype(np.int64)
    colors = np.broadcast_to(np.asarray(color, dtype=np.uint8), (len(uv), 3))

    def splat(r, c):
        d = np.arange(-r, r + 1)
        dr, dc = np.meshgrid(d, d, indexing="ij")
        rr = (rows[:, None] + dr.ravel()[None, :]).ravel()
        cc = (cols[:, None] + dc.ravel()[None, :]).ravel()
        ok = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
        out[rr[ok], cc[ok]] = np.repeat(c, d.size ** 2, axis=0)[ok]

    if outline is not None:
        splat(radius + 1, np.broadcast_to(np.asarray(outline, dtype=np.uint8), (len(uv), 3)))
    splat(radius, colors)
    return out


def upsample_grid(values: np.ndarray, hw: tuple[int, int], stride: int) -> np.ndarray:
    """(h, w, ...) values of a pixel grid of step `stride` (segprep.rays.bundle.stride_pixels: centres
    (stride - 1) // 2 + stride j + 0.5) -> (H, W, ...) nearest-neighbour image: pixel x takes grid column
    min(x // stride, w - 1)."""
    v = np.asarray(values)
    H, W = hw
    r = np.minimum(np.arange(H) // stride, v.shape[0] - 1)
    c = np.minimum(np.arange(W) // stride, v.shape[1] - 1)
    return v[r][:, c]


def _font(size: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: fixed-size bitmap font
        return ImageFont.load_default()


def caption(image: np.ndarray, text: str, size: int | None = None) -> np.ndarray:
    """`text` (may hold newlines) in white on a translucent black box at the image's top-left corner."""
    from PIL import Image, ImageDraw

    h, w = image.shape[:2]
    size = size or max(10, min(22, h // 16))
    im = Image.fromarray(np.ascontiguousarray(image, dtype=np.uint8)).convert("RGBA")
    layer = Image.new("RGBA", im.size, (0, 0, 0, 0))
    draw = ImageDraw.Draw(layer)
    font = _font(size)
    box = draw.multiline_textbbox((4, 3), text, font=font, spacing=2)
    draw.rectangle((0, 0, min(w - 1, box[2] + 4), min(h - 1, box[3] + 4)), fill=(0, 0, 0, 150))
    draw.multiline_text((4, 3), text, font=font, fill=(255, 255, 255, 255), spacing=2)
    return np.asarray(Image.alpha_composite(im, layer).convert("RGB"))


def legend_strip(width: int, entries: list[tuple[str, tuple[int, int, int]]], size: int = 14,
                 background=(255, 255, 255)) -> np.ndarray:
    """(h, width, 3) strip of colour swatches with names, wrapped over as many rows as needed."""
    from PIL import Image, ImageDraw

    font = _font(size)
    probe = ImageDraw.Draw(Image.new("RGB", (1, 1)))
    row_h = size + 8
    pos, x, y = [], 6, 4
    for name, _ in entries:
        tw = int(probe.textlength(name, font=font))
        item = size + 4 + tw + 14
        if x + item > width and x > 6:
            x, y = 6, y + row_h
        pos.append((x, y))
        x += item
    im = Image.new("RGB", (width, y + row_h + 2), background)
    draw = ImageDraw.Draw(im)
    for (name, color), (x, y) in zip(entries, pos):
        draw.rectangle((x, y + 2, x + size, y + 2 + size), fill=tuple(int(c) for c in color), outline=(0, 0, 0))
        draw.text((x + size + 4, y + 1), name, font=font, fill=(0, 0, 0))
    return np.asarray(im)


def tile(rows: list[list[np.ndarray]], gap: int = 4, background=(255, 255, 255)) -> np.ndarray:
    """Panels laid out in rows (each row left to right, rows top to bottom), `gap` px apart; panels of a row
    are top-aligned, rows left-aligned, the canvas as large as the largest row."""
    heights = [max(p.shape[0] for p in r) for r in rows]
    widths = [sum(p.shape[1] for p in r) + gap * (len(r) - 1) for r in rows]
    H, W = sum(heights) + gap * (len(rows) - 1), max(widths)
    out = np.empty((H, W, 3), dtype=np.uint8)
    out[:] = np.asarray(background, dtype=np.uint8)
    y = 0
    for r, rh in zip(rows, heights):
        x = 0
        for p in r:
            out[y:y + p.shape[0], x:x + p.shape[1]] = p
            x += p.shape[1] + gap
        y += rh + gap
    return out
