"""Procedural textures (numpy only), deterministic from a seed.

Three disjoint texture *sets*: the train set draws from one group of pattern generators, the test set
from another, and the val set (the val scenes of the texture-shift block, ``lvs.scenes.VAL_TEXTURE_BASE``)
from a third, so held-out scenes never show a texture family seen in training, and choices made on val
can see a texture shift without seeing the test's. Every texture is layered
with multi-scale value noise so that surfaces carry fine detail for correspondence and feature matching.
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass

import numpy as np

TRAIN_PATTERNS = ("stripes", "checker", "bricks", "blobs")
TEST_PATTERNS = ("plaid", "dots", "waves", "marble")
VAL_PATTERNS = ("hexes", "zigzag", "rings", "weave")
PATTERNS = {"train": TRAIN_PATTERNS, "val": VAL_PATTERNS, "test": TEST_PATTERNS}


@dataclass(frozen=True)
class TextureSpec:
    """What a surface looks like. ``pattern == "plain"`` means a flat colour (no image)."""

    texture_set: str  # "train", "val", "test" or "plain"
    pattern: str
    seed: int
    width: int
    height: int
    base_rgb: tuple[float, float, float]

    @property
    def key(self) -> str:
        r, g, b = (int(c * 255) for c in self.base_rgb)
        return f"{self.texture_set}-{self.pattern}-{self.seed}-{self.width}x{self.height}-{r:02x}{g:02x}{b:02x}"


def random_color(rng: np.random.Generator, sat=(0.15, 0.6), val=(0.45, 0.9)) -> tuple[float, float, float]:
    h = rng.random()
    s = rng.uniform(*sat)
    v = rng.uniform(*val)
    return tuple(float(c) for c in colorsys.hsv_to_rgb(h, s, v))


def _value_noise(rng: np.random.Generator, h: int, w: int, cell: int) -> np.ndarray:
    """Bilinearly interpolated lattice noise in [0, 1] with lattice spacing ``cell`` pixels."""
    gh, gw = h // cell + 2, w // cell + 2
    lattice = rng.random((gh, gw))
    y = np.arange(h) / cell
    x = np.arange(w) / cell
    y0, x0 = y.astype(int), x.astype(int)
    fy, fx = (y - y0)[:, None], (x - x0)[None, :]
    fy, fx = fy * fy * (3 - 2 * fy), fx * fx * (3 - 2 * fx)
    a = lattice[y0][:, x0]
    b = lattice[y0][:, x0 + 1]
    c = lattice[y0 + 1][:, x0]
    d = lattice[y0 + 1][:, x0 + 1]
    return (a * (1 - fx) + b * fx) * (1 - fy) + (c * (1 - fx) + d * fx) * fy


def _fractal(rng, h, w, cells=(32, 12, 4, 2)) -> np.ndarray:
    out = np.zeros((h, w))
    amp, tot = 1.0, 0.0
    for c in cells:
        out += amp * _value_noise(rng, h, w, max(1, c))
        tot += amp
        amp *= 0.6
    return out / tot


def _pattern(name: str, rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """A pattern mask in [0, 1]."""
    yy, xx = np.mgrid[0:h, 0:w].astype(float)
    if name == "stripes":
        period = rng.uniform(6, 24)
        ang = rng.choice([0.0, np.pi / 2, rng.uniform(0, np.pi)])
        t = (xx * np.cos(ang) + yy * np.sin(ang)) / period
        return (np.sin(2 * np.pi * t) > rng.uniform(-0.5, 0.5)).astype(float)
    if name == "checker":
        s = int(rng.integers(6, 24))
        return ((xx // s + yy // s) % 2).astype(float)
    if name == "bricks":
        bh = int(rng.integers(6, 14))
        bw = int(bh * rng.uniform(1.8, 3.0))
        row = yy // bh
        off = (row % 2) * (bw // 2)
        mortar = ((yy % bh) < 1.5) | (((xx + off) % bw) < 1.5)
        shade = _value_noise(rng, h, w, 3) * 0.3
        return np.where(mortar, 0.0, 0.7 + shade)
    if name == "blobs":
        return (_fractal(rng, h, w, (24, 10)) > 0.5).astype(float) * 0.8 + 0.2 * _value_noise(rng, h, w, 4)
    if name == "plaid":
        p1, p2 = rng.uniform(8, 20), rng.uniform(8, 20)
        return 0.5 * (np.sin(2 * np.pi * xx / p1) > 0.3) + 0.5 * (np.sin(2 * np.pi * yy / p2) > 0.3)
    if name == "dots":
        s = int(rng.integers(8, 18))
        r = s * rng.uniform(0.2, 0.4)
        cx, cy = (xx % s) - s / 2, (yy % s) - s / 2
        return (cx * cx + cy * cy < r * r).astype(float)
    if name == "waves":
        period = rng.uniform(8, 20)
        amp = rng.uniform(2, 8)
        return (np.sin(2 * np.pi * (yy + amp * np.sin(xx / rng.uniform(4, 10))) / period) > 0).astype(float)
    if name == "marble":
        n = _fractal(rng, h, w, (32, 16, 6))
        return 0.5 + 0.5 * np.sin(xx / rng.uniform(6, 14) + 12 * n)
    if name == "hexes":  # a honeycomb mosaic: hexagonal cells (two offset lattices), random shades
        s = rng.uniform(7, 16)
        gx, gy = s * np.sqrt(3), s * 3.0
        ia, ja = np.round(xx / gx), np.round(yy / gy)
        ib, jb = np.floor(xx / gx), np.floor(yy / gy)
        da = np.hypot(xx - gx * ia, yy - gy * ja)
        db = np.hypot(xx - gx * (ib + 0.5), yy - gy * (jb + 0.5))
        shades = rng.random(4096)
        ka = (ia * 73 + ja * 151).astype(np.int64) % 2048
        kb = 2048 + (ib * 73 + jb * 151).astype(np.int64) % 2048
        cell = np.where(da < db, shades[ka], shades[kb])
        return np.where(np.abs(da - db) < 1.0, 0.0, 0.25 + 0.75 * (cell > 0.5))
    if name == "zigzag":  # chevrons
        px, py = rng.uniform(6, 16), rng.uniform(6, 16)
        tri = np.abs((xx / px) % 2.0 - 1.0) * px * rng.uniform(0.5, 1.5)
        return (((yy + tri) / py) % 1.0 < 0.5).astype(float)
    if name == "rings":  # concentric rings around a few centres, the nearest centre wins
        centres = rng.uniform(0, [w, h], size=(int(rng.integers(3, 7)), 2))
        d = np.min(np.hypot(xx[..., None] - centres[:, 0], yy[..., None] - centres[:, 1]), axis=-1)
        return (np.sin(2 * np.pi * d / rng.uniform(6, 14)) > 0).astype(float)
    if name == "weave":  # basket weave: blocks of horizontal and vertical strands, alternating
        b = int(rng.integers(12, 28))
        n = int(rng.integers(3, 5))
        horiz = ((xx // b + yy // b) % 2) == 0
        along = np.where(horiz, yy, xx) % b
        return np.where((along % (b / n)) < 0.7 * b / n, np.where(horiz, 0.9, 0.6), 0.0)
    raise ValueError(f"unknown pattern {name!r}")


def make_texture(spec: TextureSpec) -> np.ndarray:
    """Render ``spec`` to an ``H x W x 3`` uint8 RGB image."""
    rng = np.random.default_rng(spec.seed)
    h, w = spec.height, spec.width
    base = np.array(spec.base_rgb)
    if spec.pattern == "plain":
        return np.broadcast_to((base * 255).astype(np.uint8), (h, w, 3)).copy()
    second = np.array(random_color(rng, sat=(0.2, 0.8), val=(0.2, 0.95)))
    m = _pattern(spec.pattern, rng, h, w)[..., None]
    img = base * (1 - m) + second * m
    grain = _fractal(rng, h, w, (16, 5, 2, 1))[..., None]
    img = img * (0.65 + 0.7 * grain)
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)
