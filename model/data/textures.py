"""Photographic textures from scikit-image's packaged images (installed with the wheel; nothing downloaded).

Validation and test splits use their own images, held out from training (and from each other), so that a
validation or test score is not a memorised-texture score. scikit-image ships few photographs, so the
validation set is the rest of them: a mosaic of face photographs, binary blobs, a low-contrast retina crop
and a logo.
"""

from __future__ import annotations

import functools

import cv2
import numpy as np

# Only images shipped inside the scikit-image wheel (others would need pooch + network).
TRAIN_TEXTURES = (
    "astronaut", "brick", "camera", "chelsea", "coins", "grass", "hubble_deep_field",
    "immunohistochemistry", "moon", "page", "retina", "text", "clock", "cell",
)
TEST_TEXTURES = ("coffee", "rocket", "gravel", "stereo_motorcycle")
VAL_TEXTURES = ("lfw_subset", "binary_blobs", "microaneurysms", "logo")
SPLITS = {"train": TRAIN_TEXTURES, "val": VAL_TEXTURES, "test": TEST_TEXTURES}


@functools.cache
def load_texture(name: str) -> np.ndarray:
    """Grayscale uint8 photograph by skimage.data name."""
    import skimage.data

    # binary_blobs is drawn at random on each call: fix its generator so that val renders reproduce.
    img = getattr(skimage.data, name)(**({"rng": 0} if name == "binary_blobs" else {}))
    if isinstance(img, tuple):  # stereo_motorcycle → (left, right, disparity)
        img = img[0]
    img = np.asarray(img)
    if name == "lfw_subset":  # 200 grayscale 25×25 faces in [0, 1] → one 250×500 mosaic
        img = img.reshape(10, 20, 25, 25).transpose(0, 2, 1, 3).reshape(250, 500)
    if img.dtype == bool:
        img = img.astype(np.uint8) * 255
    elif img.dtype.kind == "f":
        img = np.clip(img * 255.0, 0, 255)
    if img.ndim == 3:
        img = cv2.cvtColor(img[..., :3], cv2.COLOR_RGB2GRAY)
    return np.ascontiguousarray(img.astype(np.uint8))


def textures_for(split: str) -> tuple[str, ...]:
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; expected one of {tuple(SPLITS)}")
    return SPLITS[split]


def random_texture(
    rng: np.random.Generator, split: str, size: tuple[int, int], low_contrast_p: float = 0.3
) -> np.ndarray:
    """A (h, w) float32 texture in [0, 1]: a random crop of one photograph, or a 2×2 mosaic of crops of
    several (more variety than 14 photographs), flipped/rotated, contrast-varied, with baked-in soft
    shading so both views see the same illumination. ``low_contrast_p``: share of weakly textured surfaces
    (0 for a well-textured object)."""
    names = textures_for(split)
    h, w = size
    if rng.random() < 0.35:
        hh, hw = max(h // 2, 8), max(w // 2, 8)
        tiles = [_random_crop(rng, names, (hh, hw)) for _ in range(4)]
        tex = np.vstack([np.hstack(tiles[:2]), np.hstack(tiles[2:])])
        tex = cv2.resize(tex, (w, h), interpolation=cv2.INTER_LINEAR)
    else:
        tex = _random_crop(rng, names, (h, w))
    tex = tex.astype(np.float32) / 255.0
    # Contrast / gamma per surface: some surfaces are weakly textured, as walls and floors are.
    contrast = rng.choice([rng.uniform(0.15, 0.5), rng.uniform(0.5, 1.2)], p=[low_contrast_p, 1.0 - low_contrast_p])
    tex = np.clip((tex - tex.mean()) * contrast + rng.uniform(0.3, 0.7), 0.0, 1.0) ** rng.uniform(0.7, 1.4)
    return (tex * _shading(rng, h, w)).astype(np.float32)


def plain_texture(rng: np.random.Generator, split: str, size: tuple[int, int]) -> np.ndarray:
    """A weakly textured surface (painted wall, cupboard door, floor): a photograph squeezed to a few
    pixels and enlarged again (smooth large-scale variation, no corners), a faint trace of fine detail,
    and soft shading; SIFT finds little on it, as on the plain parts of real rooms."""
    names = textures_for(split)
    h, w = size
    small = max(2, int(rng.integers(3, 12)))
    base = _random_crop(rng, names, (small, small)).astype(np.float32)
    base = cv2.resize(base / 255.0, (w, h), interpolation=cv2.INTER_CUBIC)
    detail = _random_crop(rng, names, (h, w)).astype(np.float32) / 255.0
    tex = (base - base.mean()) * rng.uniform(0.1, 0.4) + (detail - detail.mean()) * rng.uniform(0.01, 0.05)
    tex = np.clip(tex + rng.uniform(0.35, 0.8), 0.0, 1.0)
    return (tex * _shading(rng, h, w)).astype(np.float32)


def facade_texture(
    rng: np.random.Generator, split: str, size: tuple[int, int], grid: tuple[int, int] | None = None
) -> np.ndarray:
    """A building front: one bay (a wall crop with a framed window, glazing bars and a reflecting pane)
    repeated over ``grid`` = (floors, bays), each copy with small variations (pane brightness, a lowered
    blind, a gain), as on real facades, where descriptors of different windows look alike. Without
    ``grid``, 3–10 floors and near-square bays. The texture is exactly periodic in the bay size up to the
    variations and the baked-in shading."""
    names = textures_for(split)
    h, w = size
    if grid is None:
        rows = int(rng.integers(3, 11))
        grid = (rows, max(2, int(round(rows * w / h * rng.uniform(0.8, 1.25)))))
    rows, cols = max(1, min(grid[0], h // 8)), max(1, min(grid[1], w // 8))
    th, tw = h // rows, w // cols
    wall = _random_crop(rng, names, (th, tw)).astype(np.float32) / 255.0
    wall = np.clip((wall - wall.mean()) * rng.uniform(0.2, 0.6) + rng.uniform(0.4, 0.8), 0.0, 1.0)
    ww, wh = max(int(tw * rng.uniform(0.35, 0.7)), 3), max(int(th * rng.uniform(0.35, 0.7)), 3)
    x0, y0 = (tw - ww) // 2, int((th - wh) * rng.uniform(0.3, 0.7))
    pane = _random_crop(rng, names, (wh, ww)).astype(np.float32) / 255.0
    pane = np.clip((pane - pane.mean()) * rng.uniform(0.3, 0.8) + rng.uniform(0.1, 0.4), 0.0, 1.0)
    frame = float(rng.choice([rng.uniform(0.75, 0.95), rng.uniform(0.05, 0.2)]))
    thick = max(1, int(round(0.08 * min(ww, wh))))
    bars = rng.random() < 0.6
    tile = wall.copy()
    tile[y0 : y0 + wh, x0 : x0 + ww] = pane
    cv2.rectangle(tile, (x0, y0), (x0 + ww - 1, y0 + wh - 1), frame, thick)
    if bars:
        cv2.line(tile, (x0 + ww // 2, y0), (x0 + ww // 2, y0 + wh - 1), frame, max(1, thick // 2))
        cv2.line(tile, (x0, y0 + wh // 2), (x0 + ww - 1, y0 + wh // 2), frame, max(1, thick // 2))
    pane_box = (slice(y0 + thick, y0 + wh - thick), slice(x0 + thick, x0 + ww - thick))
    gains = rng.uniform(0.85, 1.15, (rows, cols))
    blinds = (rng.random((rows, cols)) < 0.15) * rng.uniform(0.2, 0.8, (rows, cols))
    blind_level = rng.uniform(0.5, 0.9)
    tex = np.empty((rows * th, cols * tw), np.float32)
    for r in range(rows):
        for c in range(cols):
            t = tile.copy()
            p = t[pane_box]
            p *= gains[r, c]
            p[: int(blinds[r, c] * p.shape[0])] = blind_level
            tex[r * th : (r + 1) * th, c * tw : (c + 1) * tw] = t
    tex = np.pad(tex, ((0, h - rows * th), (0, w - cols * tw)), mode="wrap")  # wrap keeps the period
    tex = np.clip(tex * rng.uniform(0.9, 1.1), 0.0, 1.0)
    return (tex * _shading(rng, h, w)).astype(np.float32)


def tile_texture(rng: np.random.Generator, split: str, size: tuple[int, int], grid: tuple[int, int]) -> np.ndarray:
    """Wall tiles (a kitchen backsplash): ``grid`` = (rows, columns) of near-uniform glazed squares with
    small per-tile gains and a faint photograph in the glaze, split by darker grout lines. Like a facade's
    window grid, every tile corner looks like every other, so SIFT's nearest neighbour often picks the
    wrong one. The caller sizes the grid to the wall (tiles of a real size)."""
    names = textures_for(split)
    h, w = size
    rows, cols = max(1, min(grid[0], h // 6)), max(1, min(grid[1], w // 6))
    glaze = _random_crop(rng, names, (h, w)).astype(np.float32) / 255.0
    tex = (glaze - glaze.mean()) * rng.uniform(0.03, 0.12) + rng.uniform(0.45, 0.9)
    yy, xx = np.mgrid[0:h, 0:w]
    r, c = yy * rows // h, xx * cols // w
    tex *= rng.uniform(0.93, 1.07, (rows, cols))[r, c]
    grout = max(1, int(round(rng.uniform(0.04, 0.1) * min(h / rows, w / cols))))
    lines = ((yy * rows) % h < grout * rows) | ((xx * cols) % w < grout * cols)
    tex[lines] = rng.uniform(0.2, 0.5)
    return (np.clip(tex, 0.0, 1.0) * _shading(rng, h, w)).astype(np.float32)


def stripe_texture(rng: np.random.Generator, split: str, size: tuple[int, int]) -> np.ndarray:
    """A striped carpet or runner: one random profile of light and dark bands, 4–14 texels long, repeated
    across the texture with small per-band gains and a faint photograph in the pile. Matches along such a
    floor shift by whole periods and agree with each other: a coherent wrong cluster, which the real
    kitchen pairs show and which the filter must learn to reject."""
    names = textures_for(split)
    h, w = size
    period = int(rng.integers(4, 15))
    levels = rng.uniform(0.05, 0.9, int(rng.integers(2, 5)))  # the bands of one period, light to dark
    cuts = np.sort(rng.choice(np.arange(1, period), len(levels) - 1, replace=False))  # where each band ends
    profile = np.repeat(levels, np.diff(np.r_[0, cuts, period]))
    along = rng.random() < 0.5  # stripes across the texture's rows or its columns
    n = h if along else w
    bands = np.resize(profile, n) * rng.uniform(0.9, 1.1, n // period + 1).repeat(period)[:n]
    tex = np.broadcast_to(bands[:, None] if along else bands[None, :], (h, w)).astype(np.float32)
    pile = _random_crop(rng, names, (h, w)).astype(np.float32) / 255.0
    tex = tex + (pile - pile.mean()) * rng.uniform(0.03, 0.1)
    return (np.clip(tex, 0.0, 1.0) * _shading(rng, h, w)).astype(np.float32)


def _random_crop(rng: np.random.Generator, names: tuple[str, ...], size: tuple[int, int]) -> np.ndarray:
    """``_crop`` of one of ``names``, drawn at random (uint8)."""
    return _crop(rng, load_texture(names[rng.integers(len(names))]), size)


def _crop(rng: np.random.Generator, img: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Random crop (a random fraction of the photograph) resized to ``size``, random flip / 90° turn."""
    if rng.random() < 0.5:
        img = np.rot90(img, int(rng.integers(1, 4)))
    if rng.random() < 0.5:
        img = img[:, ::-1]
    H, W = img.shape
    frac = rng.uniform(0.35, 1.0)
    ch, cw = max(int(H * frac), 8), max(int(W * frac * rng.uniform(0.7, 1.3)), 8)
    cw = min(cw, W)
    y0, x0 = int(rng.integers(0, H - ch + 1)), int(rng.integers(0, W - cw + 1))
    crop = np.ascontiguousarray(img[y0 : y0 + ch, x0 : x0 + cw])
    interp = cv2.INTER_AREA if size[0] * size[1] < ch * cw else cv2.INTER_LINEAR
    return cv2.resize(crop, (size[1], size[0]), interpolation=interp)


def _shading(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """Smooth illumination in texture space: a linear gradient plus a soft spot (or shadow)."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    xx /= max(w - 1, 1)
    yy /= max(h - 1, 1)
    g = 1.0 + rng.uniform(-0.3, 0.3) * (xx - 0.5) + rng.uniform(-0.3, 0.3) * (yy - 0.5)
    cx, cy, r = rng.uniform(0, 1), rng.uniform(0, 1), rng.uniform(0.15, 0.6)
    g += rng.uniform(-0.35, 0.35) * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * r * r))
    return np.clip(g, 0.2, 1.6).astype(np.float32)
