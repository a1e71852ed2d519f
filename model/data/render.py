"""Photo-textured piecewise-planar scenes → SIFT 2000 + plain NN sets, OANet HDF5 (`corrmamba data render`).

A scene is a room, a street or a facade built from textured planes and boxes (textures: scikit-image's
packaged photographs, held out for the test split). Several views of each scene are rendered with exact
geometry: per-plane homographies (cv2.warpPerspective, texture tiled by reflection) composited with a
z-buffer of per-pixel inverse depth (exact occlusion, painter's order is not enough for boxes on floors),
baked Lambertian shading, then per view exposure, vignetting, blur, noise and JPEG. Every pair of views is
matched with the paper's protocol (``model.matching``: SIFT up to 2000 keypoints, plain NN, ratio and
mutual flags). Labels are epipolar (``geometry.INLIER_THRESHOLD``); ``true3d`` records whether a match is
the same visible surface point (reprojection < 3 px), so descriptor-correct matches can be told from lucky
epipolar ones.
SIFT runs once per view and serves all pairs of that view, which is what makes ≥ 5.6 pairs/s possible.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import cv2
import numpy as np

from model.data.cameras import Camera, relative_pose, sample_intrinsics, sample_motion
from model.data.hdf5 import PairRecord, pair_rng
from model.data.textures import random_texture
from model.geometry import INLIER_THRESHOLD, normalize_correspondences, symmetric_epipolar_distance_np
from model.matching import detect_sift, nn_match
from model.pipeline import MIN_CORRESPONDENCES

# Real SIFT sets come from 0.3–0.5 Mpx images (KITTI 1241×376, TUM/SUN3D 640×480); SIFT time grows with
# pixels, so the common VGA size is listed twice.
RENDER_SIZES = ((640, 480), (640, 480), (720, 540), (800, 600), (1241, 376), (960, 540))
NEAR = 0.05  # metres: polygons are clipped here before projection
TRUE3D_PX = 3.0


@dataclass
class Plane:
    P0: np.ndarray  # a corner (3,)
    U: np.ndarray  # edge vectors (3,): the quad is P0 + a·U + b·V, a, b ∈ [0, 1]
    V: np.ndarray
    tex: np.ndarray  # (hT, wT) float32, shading baked in
    texel: float  # metres per texel (the texture repeats by reflection beyond its size)

    @property
    def normal(self) -> np.ndarray:
        n = np.cross(self.U, self.V)
        return n / np.linalg.norm(n)

    def corners(self) -> np.ndarray:
        return np.stack([self.P0, self.P0 + self.U, self.P0 + self.U + self.V, self.P0 + self.V])


@dataclass
class View:
    cam: Camera
    image: np.ndarray  # uint8 (h, w)
    label: np.ndarray  # int16 (h, w): visible plane, −1 = background


# --------------------------------------------------------------------------- scenes


def _plane(rng, split, P0, U, V, f_px, dist, light, tile_m=None) -> Plane:
    P0, U, V = (np.asarray(a, np.float64) for a in (P0, U, V))
    lu, lv = np.linalg.norm(U), np.linalg.norm(V)
    # Texel density near what the camera resolves at the plane's distance (sharp but not aliased).
    texel = max(dist, 0.5) / f_px * rng.uniform(0.6, 1.6)
    tile = tile_m if tile_m is not None else rng.uniform(1.5, 6.0) * max(dist, 1.0) / 3.0
    wT = int(np.clip(min(lu, tile) / texel, 32, 1400))
    hT = int(np.clip(min(lv, tile) / texel, 32, 1400))
    # Anisotropic texel cap: keep the texture's aspect when one side hits the limit.
    texel = max(texel, min(lu, tile) / wT, min(lv, tile) / hT)
    tex = random_texture(rng, split, (hT, wT))
    n = np.cross(U, V)
    n /= np.linalg.norm(n)
    shade = 0.35 + 0.65 * abs(float(n @ light))
    return Plane(P0, U, V, tex * shade, texel)


def _box(rng, split, center_floor, size, yaw, f_px, light) -> list[Plane]:
    """Five visible faces of a box standing on the floor (y down: the top face is at y − height)."""
    sx, sy, sz = size
    c, s = math.cos(yaw), math.sin(yaw)
    ex, ez = np.array([c, 0, -s]) * sx, np.array([s, 0, c]) * sz
    ey = np.array([0, -sy, 0.0])
    base = np.asarray(center_floor, np.float64) - ex / 2 - ez / 2
    dist = float(np.linalg.norm(center_floor))
    faces = [
        (base, ex, ey), (base + ez, ex, ey), (base, ez, ey), (base + ex, ez, ey), (base + ey, ex, ez),
    ]
    return [_plane(rng, split, p, u, v, f_px, dist, light, tile_m=max(sx, sy, sz)) for p, u, v in faces]


def make_scene(rng: np.random.Generator, split: str, f_px: float) -> tuple[list[Plane], float, float]:
    """Planes, the typical scene depth (for camera motion) and the background level (sky / darkness)."""
    light = rng.normal(size=3)
    light /= np.linalg.norm(light)
    kind = rng.choice(["room", "street", "facade"], p=[0.4, 0.3, 0.3])
    planes: list[Plane] = []
    if kind == "room":
        D, W, h, Hr = rng.uniform(3, 9), rng.uniform(3, 9), rng.uniform(1.0, 1.7), rng.uniform(2.4, 3.4)
        ox = rng.uniform(-0.3, 0.3) * W
        x0, top = ox - W / 2, h - Hr
        P = lambda *a: _plane(rng, split, *a, f_px=f_px, dist=D * 0.7, light=light)  # noqa: E731
        planes.append(P((x0, top, D), (W, 0, 0), (0, Hr, 0)))  # back wall
        planes.append(P((x0, h, -3), (W, 0, 0), (0, 0, D + 3)))  # floor
        if rng.random() < 0.6:
            planes.append(P((x0, top, -3), (W, 0, 0), (0, 0, D + 3)))  # ceiling
        for xw in (x0, x0 + W):
            if rng.random() < 0.8:
                planes.append(P((xw, top, -3), (0, 0, D + 3), (0, Hr, 0)))  # side walls
        for _ in range(int(rng.integers(1, 5))):
            size = rng.uniform([0.3, 0.3, 0.3], [1.6, 1.5, 1.2])
            cf = (rng.uniform(x0 + 0.5, x0 + W - 0.5), h, rng.uniform(1.5, max(D - 0.5, 1.6)))
            planes += _box(rng, split, cf, size, rng.uniform(-0.8, 0.8), f_px, light)
        for _ in range(int(rng.integers(0, 3))):  # posters / pictures just in front of the back wall
            pw, ph = rng.uniform(0.4, 1.5), rng.uniform(0.3, 1.2)
            px, py = rng.uniform(x0, x0 + W - pw), rng.uniform(top, h - ph)
            planes.append(_plane(rng, split, (px, py, D - 0.02), (pw, 0, 0), (0, ph, 0), f_px, D, light, pw))
        depth, background = D * rng.uniform(0.5, 0.9), rng.uniform(0.05, 0.3)
    elif kind == "street":
        h, far = rng.uniform(1.3, 1.9), rng.uniform(60, 120)
        planes.append(_plane(rng, split, (-40, h, -5), (80, 0, 0), (0, 0, far + 5), f_px, 6.0, light))
        for side in (-1, 1):
            if rng.random() < 0.85:
                xs = side * rng.uniform(4, 12)
                z = -5.0
                while z < far:
                    seg, hgt = rng.uniform(8, 30), rng.uniform(6, 25)
                    x = xs + rng.uniform(-0.5, 0.5)
                    planes.append(_plane(rng, split, (x, h - hgt, z), (0, 0, seg), (0, hgt, 0), f_px,
                                         max(abs(x), z + seg / 2), light))
                    z += seg
        if rng.random() < 0.5:
            zf, hgt = rng.uniform(30, 100), rng.uniform(8, 30)
            planes.append(_plane(rng, split, (-15, h - hgt, zf), (30, 0, 0), (0, hgt, 0), f_px, zf, light))
        for _ in range(int(rng.integers(1, 5))):
            size = rng.uniform([1.5, 1.2, 1.5], [2.2, 2.5, 5.0])
            cf = (rng.uniform(-5, 5), h, rng.uniform(5, 40))
            planes += _box(rng, split, cf, size, rng.uniform(-0.3, 0.3), f_px, light)
        depth, background = rng.uniform(8, 30), rng.uniform(0.6, 0.95)
    else:
        D, h = float(np.exp(rng.uniform(np.log(8), np.log(40)))), rng.uniform(1.4, 1.8)
        W, H = D * rng.uniform(1.2, 2.5), D * rng.uniform(0.6, 1.2)
        ang = rng.uniform(-0.5, 0.5)
        u = np.array([math.cos(ang), 0, -math.sin(ang)]) * W
        p0 = np.array([0, h - H, D]) - u / 2
        planes.append(_plane(rng, split, p0, u, (0, H, 0), f_px, D, light))
        planes.append(_plane(rng, split, (-3 * D, h, -5), (6 * D, 0, 0), (0, 0, 2 * D), f_px, D / 3, light))
        for _ in range(int(rng.integers(1, 5))):  # protrusions: porches, columns, kiosks
            size = rng.uniform([0.05, 0.1, 0.05], [0.3, 0.5, 0.2]) * D
            a = rng.uniform(0.1, 0.9)
            cf = p0 + u * a + np.array([0, H, 0]) - np.array([-math.sin(ang), 0, -math.cos(ang)]) * size[2]
            cf[1] = h
            planes += _box(rng, split, cf, size, ang, f_px, light)
        depth, background = D, rng.uniform(0.6, 0.95)
    return planes, float(depth), float(background)


# --------------------------------------------------------------------------- rendering


def _clip_near(Xc: np.ndarray) -> np.ndarray:
    """Sutherland–Hodgman clip of a camera-frame polygon to z ≥ NEAR."""
    out = []
    for i in range(len(Xc)):
        a, b = Xc[i], Xc[(i + 1) % len(Xc)]
        ina, inb = a[2] >= NEAR, b[2] >= NEAR
        if ina:
            out.append(a)
        if ina != inb:
            s = (NEAR - a[2]) / (b[2] - a[2])
            out.append(a + s * (b - a))
    return np.array(out)


def render_view(planes: list[Plane], cam: Camera, background: float, rng: np.random.Generator) -> View:
    w, h = cam.width, cam.height
    img = np.full((h, w), background, np.float32)
    if background > 0.5:  # sky: brighter towards the top
        img *= np.linspace(1.05, 0.9, h, dtype=np.float32)[:, None]
    zbuf = np.zeros((h, w), np.float32)  # inverse depth; 0 = infinitely far
    label = np.full((h, w), -1, np.int16)
    Kinv = np.linalg.inv(cam.K)
    for k, pl in enumerate(planes):
        Xc = pl.corners() @ cam.R.T + cam.t
        poly = _clip_near(Xc)
        if len(poly) < 3:
            continue
        uv = poly[:, :2] / poly[:, 2:3] @ cam.K[:2, :2].T + cam.K[:2, 2]
        x0, y0 = np.floor(uv.min(0)).astype(np.int64)
        x1, y1 = np.ceil(uv.max(0)).astype(np.int64)
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1 + 1, w), min(y1 + 1, h)
        if x0 >= x1 or y0 >= y1:
            continue
        bw, bh = int(x1 - x0), int(y1 - y0)
        mask = np.zeros((bh, bw), np.uint8)
        pts = np.round((np.clip(uv, -1e6, 1e6) - [x0, y0]) * 16).astype(np.int32)
        cv2.fillConvexPoly(mask, pts, 1, lineType=cv2.LINE_AA, shift=4)
        mask = mask > 0
        # Texture → image homography (texel coordinates, origin at P0), shifted to the ROI.
        Uh, Vh = pl.U / np.linalg.norm(pl.U) * pl.texel, pl.V / np.linalg.norm(pl.V) * pl.texel
        H = cam.K @ np.stack([cam.R @ Uh, cam.R @ Vh, cam.R @ pl.P0 + cam.t], axis=1)
        H = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1.0]]) @ H
        warped = cv2.warpPerspective(pl.tex, H, (bw, bh), flags=cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_REFLECT)
        # Inverse depth of the plane is affine in pixels: 1/z = (K⁻ᵀ n_c / d_c) · (u, v, 1).
        n_c = cam.R @ pl.normal
        d_c = float(n_c @ (cam.R @ pl.P0 + cam.t))
        if abs(d_c) < 1e-9:
            continue  # plane through the camera centre: seen edge-on
        c = Kinv.T @ n_c / d_c
        uu = np.arange(x0, x1, dtype=np.float32)
        vv = np.arange(y0, y1, dtype=np.float32)
        invz = (c[0] * uu)[None, :] + (c[1] * vv)[:, None] + np.float32(c[2])
        roi = (slice(y0, y1), slice(x0, x1))
        upd = mask & (invz > zbuf[roi])
        zbuf[roi] = np.where(upd, invz, zbuf[roi])
        img[roi] = np.where(upd, warped, img[roi])
        label[roi] = np.where(upd, np.int16(k), label[roi])
    return View(cam, _photometric(img, rng), label)


def _photometric(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Per-view camera effects: exposure, gamma, vignetting, defocus / motion blur, noise, JPEG."""
    h, w = img.shape
    img = img * rng.uniform(0.7, 1.3)
    if rng.random() < 0.5:
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        r2 = ((xx - w / 2) ** 2 + (yy - h / 2) ** 2) / (0.25 * (w * w + h * h))
        img = img * (1.0 - rng.uniform(0.0, 0.35) * r2)
    img = np.clip(img, 0.0, 1.0) ** rng.uniform(0.8, 1.25)
    u = rng.random()
    if u < 0.55:
        img = cv2.GaussianBlur(img, (0, 0), rng.uniform(0.3, 1.3))
    elif u < 0.7:  # motion blur along a random direction
        L = int(rng.integers(3, 8))
        kern = np.zeros((L, L), np.float32)
        kern[L // 2, :] = 1.0 / L
        rot = cv2.getRotationMatrix2D(((L - 1) / 2, (L - 1) / 2), rng.uniform(0, 180), 1.0)
        kern = cv2.warpAffine(kern, rot, (L, L))
        img = cv2.filter2D(img, -1, kern / max(kern.sum(), 1e-6))
    img = img * 255.0 + rng.normal(0.0, rng.uniform(0.5, 4.0), img.shape).astype(np.float32)
    out = np.clip(img, 0, 255).astype(np.uint8)
    ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(55, 96))])
    return cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE) if ok else out


# --------------------------------------------------------------------------- ground truth


def surface_points(planes: list[Plane], view: View, pix: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Reference-frame 3D points (M, 3) of view pixels on their visible plane, and plane ids (−1: none)."""
    h, w = view.label.shape
    ij = np.round(pix).astype(np.int64)
    ij[:, 0] = ij[:, 0].clip(0, w - 1)
    ij[:, 1] = ij[:, 1].clip(0, h - 1)
    pid = view.label[ij[:, 1], ij[:, 0]].astype(np.int64)
    C = view.cam.center()
    rays = np.concatenate([pix, np.ones((len(pix), 1))], 1) @ np.linalg.inv(view.cam.K).T @ view.cam.R
    X = np.full((len(pix), 3), np.nan)
    for k in np.unique(pid[pid >= 0]):
        m = pid == k
        n = planes[k].normal
        lam = (n @ planes[k].P0 - n @ C) / (rays[m] @ n)
        X[m] = C + lam[:, None] * rays[m]
    return X, pid


def true3d_flags(planes: list[Plane], v1: View, v2: View, pix: np.ndarray) -> np.ndarray:
    """Match (N, 4) pixels is the same surface point, visible in both views (reprojection < 3 px)."""
    if len(pix) == 0:
        return np.zeros(0, bool)
    X, pid = surface_points(planes, v1, pix[:, :2])
    q, z = v2.cam.project(np.nan_to_num(X, nan=0.0))
    h, w = v2.label.shape
    ok = (pid >= 0) & (z > NEAR) & np.all(np.isfinite(q), 1)
    ok &= (q[:, 0] >= 0) & (q[:, 0] <= w - 1) & (q[:, 1] >= 0) & (q[:, 1] <= h - 1)
    qi = np.round(np.where(ok[:, None], q, 0)).astype(np.int64)
    ok &= v2.label[qi[:, 1], qi[:, 0]] == pid  # not occluded in view 2
    ok &= np.linalg.norm(q - pix[:, 2:], axis=1) < TRUE3D_PX
    return ok


# --------------------------------------------------------------------------- scenes → pairs


@dataclass
class SceneRender:
    planes: list[Plane]
    views: list[View]


def render_scene(rng: np.random.Generator, split: str, n_views: int) -> SceneRender:
    K, w, h = sample_intrinsics(rng, RENDER_SIZES)
    planes, depth, background = make_scene(rng, split, float(K[0, 0]))
    cams = [Camera(K, w, h, np.eye(3), np.zeros(3))]
    for _ in range(n_views - 1):
        K2 = K
        if rng.random() < 0.3:  # zoom / another camera
            K2 = K.copy()
            K2[0, 0] *= rng.uniform(0.8, 1.25)
            K2[1, 1] = K2[0, 0] * K[1, 1] / K[0, 0]
        R, t, _ = sample_motion(rng, depth, max_rot_deg=35.0)
        cams.append(Camera(K2, w, h, R, t))
    return SceneRender(planes, [render_view(planes, c, background, rng) for c in cams])


def scene_pairs(seed: int, index: int, split: str, n_views: int, min_true: int) -> list[PairRecord]:
    """All pairs of views of scene ``index``: SIFT once per view, NN matching per ordered pair."""
    rng = pair_rng(seed, index)
    sc = render_scene(rng, split, n_views)
    feats = [detect_sift(v.image) for v in sc.views]
    recs = []
    for i, j in itertools.combinations(range(n_views), 2):
        if rng.random() < 0.5:
            i, j = j, i
        (k1, d1), (k2, d2) = feats[i], feats[j]
        idx1, idx2, ratio, mutual = nn_match(d1, d2)
        if len(idx1) < MIN_CORRESPONDENCES:
            continue
        pix = np.concatenate([k1[idx1], k2[idx2]], 1).astype(np.float64)
        c1, c2 = sc.views[i].cam, sc.views[j].cam
        R, t = relative_pose(c1, c2)
        x = normalize_correspondences(pix, c1.K, c2.K)
        ys = symmetric_epipolar_distance_np(x, R, t)
        t3 = true3d_flags(sc.planes, sc.views[i], sc.views[j], pix)
        if t3.sum() < min_true:  # no real overlap: real datasets pick pairs that see common structure
            continue
        recs.append(PairRecord(x, ys, R, t, ratio, mutual, c1.K, c2.K, true3d=t3,
                               extra={"true3d_ratio": float(t3.mean()),
                                      "true3d_among_inliers": float(t3[ys < INLIER_THRESHOLD].mean())
                                      if (ys < INLIER_THRESHOLD).any() else float("nan")}))
    return recs


class RenderJob:
    """Picklable per-scene job for the spawned pool."""

    def __init__(self, split: str, n_views: int, min_true: int, offset: int = 0) -> None:
        self.split, self.n_views, self.min_true, self.offset = split, n_views, min_true, offset

    def __call__(self, seed: int, index: int) -> list[PairRecord]:
        return scene_pairs(seed, self.offset + index, self.split, self.n_views, self.min_true)
