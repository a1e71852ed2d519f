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

A profile (``PROFILES``, `--profile`) chooses how scenes, cameras and camera effects are drawn; geometry,
labels, matching and the file layout are the same for all. ``default`` is the original sampling (its output
for a seed is unchanged); ``indoor``, ``object``, ``facade``, ``wide`` and ``kitchen`` aim at the real cases
where the filter loses (docs/model.md, "Data"); ``mixed`` draws one of the first five per scene.
"""

from __future__ import annotations

import functools
import itertools
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from model.data.cameras import (
    Camera,
    Pose,
    relative_pose,
    sample_handheld,
    sample_intrinsics,
    sample_motion,
    sample_object_orbit,
    sample_wide_baseline,
)
from model.data.hdf5 import PairRecord, pair_rng
from model.data.scenes import Plane, Scene, facade_scene, indoor_scene, kitchen_scene, make_scene, object_scene
from model.geometry import INLIER_THRESHOLD, normalize_correspondences, symmetric_epipolar_distance_np
from model.matching import detect_sift, nn_match
from model.pipeline import MIN_CORRESPONDENCES

# Real SIFT sets come from 0.3–0.5 Mpx images (KITTI 1241×376, TUM/SUN3D 640×480); SIFT time grows with
# pixels, so the common VGA size is listed twice.
RENDER_SIZES = ((640, 480), (640, 480), (720, 540), (800, 600), (1241, 376), (960, 540))
# Handheld Kinect / phone captures: VGA landscape and portrait, phone video downscaled to 960×540.
INDOOR_SIZES = ((640, 480), (640, 480), (480, 640))
PHONE_SIZES = ((640, 480), (480, 640), (960, 540), (540, 960))
# Wider spread of shapes: portrait, 16:9 (1080p downscaled by 2 and 1.875, 360p) and KITTI; all ≤ 0.6 Mpx so
# that SIFT time stays near the default profile's.
WIDE_SIZES = ((640, 480), (480, 640), (640, 360), (360, 640), (960, 540), (540, 960), (1024, 576), (800, 600),
              (1241, 376))
NEAR = 0.05  # metres: polygons are clipped here before projection
TRUE3D_PX = 3.0


@dataclass
class View:
    cam: Camera
    image: np.ndarray  # uint8 (h, w)
    label: np.ndarray  # int16 (h, w): visible plane, −1 = background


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


@dataclass(frozen=True)
class Photometric:
    """Per-view camera effects of a profile; the defaults are the original renders'."""

    blur_cdf: tuple[float, float] = (0.55, 0.7)  # u < [0]: defocus blur, u < [1]: motion blur, else sharp
    motion_len: tuple[int, int] = (3, 8)  # motion blur length in pixels, [low, high)
    noise: tuple[float, float] = (0.5, 4.0)  # sensor noise σ range, grey levels
    # Odd blur lengths only: an even line kernel shifts the image by half a pixel. Off in the default
    # profile, whose output for a seed is kept as it was.
    centred_blur: bool = False


ORIGINAL_PHOTOMETRIC = Photometric()
# Handheld indoor captures (Kinect colour): blur on most views, stronger motion blur, more sensor noise.
HANDHELD_PHOTOMETRIC = Photometric(blur_cdf=(0.2, 0.85), motion_len=(3, 16), noise=(1.0, 6.0), centred_blur=True)


def render_view(
    planes: list[Plane], cam: Camera, background: float, rng: np.random.Generator,
    photometric: Photometric = ORIGINAL_PHOTOMETRIC,
) -> View:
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
    return View(cam, _photometric(img, rng, photometric), label)


def motion_blur(img: np.ndarray, length: int, angle_deg: float) -> np.ndarray:
    """Linear motion blur: a line kernel of ``length`` pixels turned to ``angle_deg`` (cv2.filter2D)."""
    kern = np.zeros((length, length), np.float32)
    kern[length // 2, :] = 1.0 / length
    rot = cv2.getRotationMatrix2D(((length - 1) / 2, (length - 1) / 2), angle_deg, 1.0)
    kern = cv2.warpAffine(kern, rot, (length, length))
    return cv2.filter2D(img, -1, kern / max(kern.sum(), 1e-6))


def _photometric(img: np.ndarray, rng: np.random.Generator, p: Photometric) -> np.ndarray:
    """Per-view camera effects: exposure, gamma, vignetting, defocus / motion blur, noise, JPEG."""
    h, w = img.shape
    img = img * rng.uniform(0.7, 1.3)
    if rng.random() < 0.5:
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        r2 = ((xx - w / 2) ** 2 + (yy - h / 2) ** 2) / (0.25 * (w * w + h * h))
        img = img * (1.0 - rng.uniform(0.0, 0.35) * r2)
    img = np.clip(img, 0.0, 1.0) ** rng.uniform(0.8, 1.25)
    u = rng.random()
    if u < p.blur_cdf[0]:
        img = cv2.GaussianBlur(img, (0, 0), rng.uniform(0.3, 1.3))
    elif u < p.blur_cdf[1]:  # motion blur along a random direction
        L = int(rng.integers(*p.motion_len))
        img = motion_blur(img, L | 1 if p.centred_blur else L, rng.uniform(0, 180))
    img = img * 255.0 + rng.normal(0.0, rng.uniform(*p.noise), img.shape).astype(np.float32)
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
    profile: str = "default"  # the profile that drew the scene (one of the five under ``mixed``)


def _relative_cameras(
    rng: np.random.Generator, K: np.ndarray, w: int, h: int, depth: float, n_views: int,
    motion: Callable[[np.random.Generator, float], Pose], zoom_p: float = 0.3, zoom=(0.8, 1.25),
) -> list[Camera]:
    """Camera 1 at the origin; each other view from its own ``motion`` relative to it, sometimes zoomed."""
    cams = [Camera(K, w, h, np.eye(3), np.zeros(3))]
    for _ in range(n_views - 1):
        K2 = K
        if rng.random() < zoom_p:  # zoom / another camera
            K2 = K.copy()
            K2[0, 0] *= rng.uniform(*zoom)
            K2[1, 1] = K2[0, 0] * K[1, 1] / K[0, 0]
        R, t = motion(rng, depth)
        cams.append(Camera(K2, w, h, R, t))
    return cams


def _joint_cameras(
    rng: np.random.Generator, K: np.ndarray, w: int, h: int, depth: float, n_views: int,
    poses: Callable[[np.random.Generator, float, int], list[Pose]],
) -> list[Camera]:
    """All views of one camera (same K), posed together by ``poses``."""
    return [Camera(K, w, h, R, t) for R, t in poses(rng, depth, n_views)]


def _free_motion(rng: np.random.Generator, depth: float) -> Pose:
    R, t, _ = sample_motion(rng, depth, max_rot_deg=35.0)
    return R, t


@dataclass(frozen=True)
class Profile:
    """How a profile draws a scene: image sizes, field of view and focal range, the scene, the cameras,
    the camera effects."""

    sizes: tuple[tuple[int, int], ...]
    fov_deg: tuple[float, float]
    f_range: tuple[float, float]
    scene: Callable[[np.random.Generator, str, float], Scene]
    cameras: Callable[..., list[Camera]]
    photometric: Photometric


PROFILES: dict[str, Profile] = {
    # The original renders: rooms, streets, facades; free motions up to 35°.
    "default": Profile(RENDER_SIZES, (35.0, 95.0), (400.0, 2000.0), make_scene,
                       functools.partial(_relative_cameras, motion=_free_motion), ORIGINAL_PHOTOMETRIC),
    # Handheld indoor (Kinect-like field of view): plain walls, strong roll between views, motion blur on
    # most views, more sensor noise.
    "indoor": Profile(INDOOR_SIZES, (50.0, 75.0), (250.0, 2500.0), indoor_scene,
                      functools.partial(_joint_cameras, poses=sample_handheld),
                      HANDHELD_PHOTOMETRIC),
    # A phone circling textured objects on a plain table, views ≤ 30° apart.
    "object": Profile(PHONE_SIZES, (50.0, 75.0), (250.0, 2500.0), object_scene,
                      functools.partial(_joint_cameras, poses=sample_object_orbit),
                      Photometric(blur_cdf=(0.5, 0.7), motion_len=(3, 12), centred_blur=True)),
    # Window-grid facades seen from wide baselines.
    "facade": Profile(RENDER_SIZES, (40.0, 90.0), (400.0, 2000.0), facade_scene,
                      functools.partial(_relative_cameras, motion=sample_wide_baseline), ORIGINAL_PHOTOMETRIC),
    # The default scenes and motions with more image shapes, fields of view 30–100° and stronger zooms.
    "wide": Profile(WIDE_SIZES, (30.0, 100.0), (150.0, 3000.0), make_scene,
                    functools.partial(_relative_cameras, motion=_free_motion, zoom_p=0.5, zoom=(0.7, 1.4)),
                    ORIGINAL_PHOTOMETRIC),
    # A kitchen from eye height, looking down at a table (7-Scenes' redkitchen): printed matter on the
    # table, cupboards and a tiled backsplash behind, the indoor profile's handheld cameras and effects.
    "kitchen": Profile(INDOOR_SIZES, (50.0, 75.0), (250.0, 2500.0), kitchen_scene,
                       functools.partial(_joint_cameras, poses=sample_handheld),
                       HANDHELD_PHOTOMETRIC),
}
# ``mixed``: each scene draws one of these, equally often. ``kitchen`` came later and is not among them, so
# that a mixed file made with an earlier version is made again, scene for scene, from its seed.
MIXED = ("default", "indoor", "object", "facade", "wide")
PROFILE_NAMES = (*PROFILES, "mixed")


def resolve_profile(rng: np.random.Generator, profile: str) -> str:
    """``profile`` itself, or for ``mixed`` the scene's own draw among ``MIXED`` (the scene's first draw)."""
    if profile not in PROFILE_NAMES:
        raise ValueError(f"unknown render profile {profile!r}; expected one of {PROFILE_NAMES}")
    return MIXED[int(rng.integers(len(MIXED)))] if profile == "mixed" else profile


def sample_scene(
    rng: np.random.Generator, split: str, n_views: int, profile: str = "default"
) -> tuple[str, list[Plane], list[Camera], float]:
    """The profile actually used (``mixed`` resolved), the planes, the cameras and the background level."""
    profile = resolve_profile(rng, profile)
    pr = PROFILES[profile]
    K, w, h = sample_intrinsics(rng, pr.sizes, pr.f_range, pr.fov_deg)
    planes, depth, background = pr.scene(rng, split, float(K[0, 0]))
    return profile, planes, pr.cameras(rng, K, w, h, depth, n_views), background


def render_scene(rng: np.random.Generator, split: str, n_views: int, profile: str = "default") -> SceneRender:
    name, planes, cams, background = sample_scene(rng, split, n_views, profile)
    photometric = PROFILES[name].photometric
    return SceneRender(planes, [render_view(planes, c, background, rng, photometric) for c in cams], name)


def scene_pairs(
    seed: int, index: int, split: str, n_views: int, min_true: int, profile: str = "default"
) -> list[PairRecord]:
    """All pairs of views of scene ``index``: SIFT once per view, NN matching per ordered pair."""
    rng = pair_rng(seed, index)
    sc = render_scene(rng, split, n_views, profile)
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

    def __init__(self, split: str, n_views: int, min_true: int, offset: int = 0, profile: str = "default") -> None:
        self.split, self.n_views, self.min_true, self.offset = split, n_views, min_true, offset
        self.profile = profile

    def __call__(self, seed: int, index: int) -> list[PairRecord]:
        return scene_pairs(seed, self.offset + index, self.split, self.n_views, self.min_true, self.profile)
