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

    img = getattr(skimage.data, name)()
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


def random_texture(rng: np.random.Generator, split: str, size: tuple[int, int]) -> np.ndarray:
    """A (h, w) float32 texture in [0, 1]: a random crop of one photograph, or a 2×2 mosaic of crops of
    several (more variety than 14 photographs), flipped/rotated, contrast-varied, with baked-in soft
    shading so both views see the same illumination."""
    names = textures_for(split)
    h, w = size
    if rng.random() < 0.35:
        hh, hw = max(h // 2, 8), max(w // 2, 8)
        tiles = [_crop(rng, load_texture(names[rng.integers(len(names))]), (hh, hw)) for _ in range(4)]
        tex = np.vstack([np.hstack(tiles[:2]), np.hstack(tiles[2:])])
        tex = cv2.resize(tex, (w, h), interpolation=cv2.INTER_LINEAR)
    else:
        tex = _crop(rng, load_texture(names[rng.integers(len(names))]), (h, w))
    tex = tex.astype(np.float32) / 255.0
    # Contrast / gamma per surface: some surfaces are weakly textured, as walls and floors are.
    contrast = rng.choice([rng.uniform(0.15, 0.5), rng.uniform(0.5, 1.2)], p=[0.3, 0.7])
    tex = np.clip((tex - tex.mean()) * contrast + rng.uniform(0.3, 0.7), 0.0, 1.0) ** rng.uniform(0.7, 1.4)
    return (tex * _shading(rng, h, w)).astype(np.float32)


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
