"""Rendered rulers and crack-width gauges on real surface photos: the training data of the ruler
model. No real ruler photos were available, so every ruler here is drawn: a yellow, white or
black body, millimetre tick marks (longer every 5 and 10), numbers every centimetre, or a
crack-width gauge card (bars of growing width with their labels), under a random rotation, a
mild perspective, a drop shadow, blur, noise and a lighting change.

`render(surface, rng)` returns (image, mask, scales): the mask holds 1 on every ruler pixel
(instances are its connected components; at most two per image, never touching), and scales
lists the pixels per millimetre of each ruler drawn (gauges have no millimetre ticks: they are
not listed), after any shrinking to fit the photo.
"""

from __future__ import annotations

import random

import numpy as np
from PIL import Image, ImageDraw, ImageFilter, ImageFont

COLOURS = [  # (body, marks)
    ((235, 200, 40), (20, 20, 20)),
    ((240, 240, 235), (15, 15, 15)),
    ((25, 25, 25), (240, 240, 240)),
    ((250, 150, 30), (10, 10, 10)),
]


def _font(size: int):
    try:
        return ImageFont.load_default(size=max(8, size))
    except TypeError:  # Pillow without scalable default font
        return ImageFont.load_default()


def _ruler(length_mm: int, px_per_mm: float, height_px: int, rng: random.Random) -> Image.Image:
    body, marks = rng.choice(COLOURS)
    w = int(round(length_mm * px_per_mm)) + 2 * int(px_per_mm * 3)
    h = height_px
    img = Image.new("RGBA", (w, h), body + (255,))
    d = ImageDraw.Draw(img)
    x0 = int(px_per_mm * 3)
    line = max(1, int(round(px_per_mm * 0.25)))
    font = _font(int(h * 0.3))
    for mm in range(length_mm + 1):
        x = x0 + mm * px_per_mm
        tick = h * (0.45 if mm % 10 == 0 else 0.32 if mm % 5 == 0 else 0.2)
        d.line([(x, 0), (x, tick)], fill=marks + (255,), width=line)
        if mm % 10 == 0 and mm > 0:
            d.text((x + 2, tick + 1), str(mm // 10), fill=marks + (255,), font=font)
    return img


def _gauge(px_per_mm: float, rng: random.Random) -> Image.Image:
    body, marks = rng.choice(COLOURS[:2])
    widths = [0.1, 0.2, 0.3, 0.5, 0.7, 1.0, 1.5, 2.0]
    step = max(8, int(px_per_mm * 4))
    w = step * (len(widths) + 1)
    h = max(24, int(px_per_mm * 12))
    img = Image.new("RGBA", (w, h), body + (255,))
    d = ImageDraw.Draw(img)
    font = _font(int(h * 0.22))
    for i, mm in enumerate(widths):
        x = step * (i + 1)
        bw = max(1, int(round(mm * px_per_mm)))
        d.rectangle([x, int(h * 0.1), x + bw, int(h * 0.6)], fill=marks + (255,))
        d.text((x - 2, int(h * 0.65)), f"{mm:g}", fill=marks + (255,), font=font)
    return img


def _warp(obj: Image.Image, angle: float, rng: random.Random) -> Image.Image:
    """Rotates and applies a mild perspective (one end a little narrower)."""
    w, h = obj.size
    shrink = rng.uniform(0.0, 0.15) * h
    coeffs = _perspective_coeffs(
        [(0, 0), (w, shrink / 2), (w, h - shrink / 2), (0, h)], [(0, 0), (w, 0), (w, h), (0, h)]
    )
    obj = obj.transform((w, h), Image.Transform.PERSPECTIVE, coeffs, Image.Resampling.BICUBIC)
    return obj.rotate(angle, resample=Image.Resampling.BICUBIC, expand=True)


def _perspective_coeffs(src, dst):
    a = []
    for (x, y), (u, v) in zip(dst, src):
        a.append([x, y, 1, 0, 0, 0, -u * x, -u * y])
        a.append([0, 0, 0, x, y, 1, -v * x, -v * y])
    b = np.array(src, dtype=np.float64).reshape(8)
    return np.linalg.solve(np.array(a, dtype=np.float64), b).tolist()


def render(surface: np.ndarray, rng: random.Random, px_per_mm_range=(1.5, 6.0)):
    """Draws one or two rulers or gauges on `surface` (H×W×3 uint8), at a scale drawn from
    `px_per_mm_range` (the training range by default)."""
    h, w = surface.shape[:2]
    base = Image.fromarray(surface).convert("RGBA")
    mask = np.zeros((h, w), np.uint8)
    placed = []
    px_per_mm = rng.uniform(*px_per_mm_range)
    scales = []
    for _ in range(1 if rng.random() < 0.7 else 2):
        shrink = 1.0
        is_ruler = rng.random() < 0.8
        if is_ruler:
            length = rng.randint(8, 30) * 10
            obj = _ruler(length, px_per_mm, int(px_per_mm * rng.uniform(6, 12)), rng)
        else:
            obj = _gauge(px_per_mm, rng)
        obj = _warp(obj, rng.uniform(0, 360), rng)
        ow, oh = obj.size
        if ow >= w or oh >= h:
            shrink = 0.9 * min(w / ow, h / oh)
            obj = obj.resize((max(1, int(ow * shrink)), max(1, int(oh * shrink))))
            ow, oh = obj.size
        for _attempt in range(10):
            x, y = rng.randint(0, w - ow), rng.randint(0, h - oh)
            box = (x - 4, y - 4, x + ow + 4, y + oh + 4)
            if all(box[2] < p[0] or box[0] > p[2] or box[3] < p[1] or box[1] > p[3] for p in placed):
                break
        else:
            continue
        placed.append(box)
        if is_ruler:
            scales.append(px_per_mm * shrink)
        alpha = np.asarray(obj)[..., 3]
        # Drop shadow: the silhouette, darkened and offset.
        shadow = Image.new("RGBA", obj.size, (0, 0, 0, 0))
        shadow.putalpha(Image.fromarray((alpha * rng.uniform(0.2, 0.5)).astype(np.uint8)))
        shadow = shadow.filter(ImageFilter.GaussianBlur(rng.uniform(1, 4)))
        dx, dy = rng.randint(-6, 6), rng.randint(-6, 6)
        base.alpha_composite(shadow, (min(max(0, x + dx), w - ow), min(max(0, y + dy), h - oh)))
        base.alpha_composite(obj, (x, y))
        region = mask[y : y + oh, x : x + ow]
        region[alpha > 127] = 1
    img = base.convert("RGB")
    if rng.random() < 0.6:
        img = img.filter(ImageFilter.GaussianBlur(rng.uniform(0.3, 1.5)))
    out = np.asarray(img).astype(np.float32)
    out = out * rng.uniform(0.75, 1.25) + rng.uniform(-15, 15)
    out += np.random.default_rng(rng.randint(0, 2**31)).normal(0, rng.uniform(0, 5), out.shape)
    return np.clip(out, 0, 255).astype(np.uint8), mask, scales
