"""Camera intrinsics and relative motions like real captures (shared by `synth` and `render`).

Convention (docs/architecture.md): a camera pose (R, t) maps reference-frame points into the camera, X_c = R·X + t;
the reference frame is camera 1, so pair poses are directly the OANet (R, t).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from model.geometry import angle_axis_to_rotation, intrinsics_matrix

IMAGE_SIZES = ((640, 480), (800, 600), (1024, 768), (1280, 720), (1241, 376), (1600, 1200), (1280, 960))
MOTIONS = ("forward", "sideways", "orbit", "general")


@dataclass
class Camera:
    K: np.ndarray
    width: int
    height: int
    R: np.ndarray  # reference → camera
    t: np.ndarray  # (3,)

    def project(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (M, 2) and depths (M,) of reference-frame points X (M, 3)."""
        Xc = X @ self.R.T + self.t
        z = Xc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = Xc[:, :2] / z[:, None]
        return uv @ self.K[:2, :2].T + self.K[:2, 2], z

    def center(self) -> np.ndarray:
        return -self.R.T @ self.t


def relative_pose(c1: Camera, c2: Camera) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) with X2 = R·X1 + t between two cameras posed in a common frame."""
    R = c2.R @ c1.R.T
    return R, c2.t - R @ c1.t


def sample_intrinsics(rng: np.random.Generator, sizes=IMAGE_SIZES, f_range=(400.0, 2000.0), fov_deg=(35.0, 95.0)):
    """Image size and K: horizontal field of view in ``fov_deg`` (clipped to the focal range), principal
    point near the centre, near-square pixels."""
    w, h = sizes[rng.integers(len(sizes))]
    fov = np.deg2rad(rng.uniform(*fov_deg))
    f = float(np.clip(0.5 * w / np.tan(fov / 2.0), *f_range))
    cx = (w - 1) / 2.0 + rng.normal(0.0, 0.01 * w)
    cy = (h - 1) / 2.0 + rng.normal(0.0, 0.01 * h)
    return intrinsics_matrix(f, f * rng.uniform(0.995, 1.005), cx, cy), int(w), int(h)


def look_at(center: np.ndarray, target: np.ndarray, roll_deg: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Pose (R, t) of a camera at ``center`` looking at ``target`` (y down, like camera 1)."""
    z = target - center
    z = z / np.linalg.norm(z)
    down = np.array([0.0, 1.0, 0.0])
    x = np.cross(down, z)
    if np.linalg.norm(x) < 1e-6:  # looking straight up/down
        x = np.array([1.0, 0.0, 0.0])
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    Rwc = np.stack([x, y, z], axis=1)  # camera axes in the reference frame
    R = angle_axis_to_rotation(np.array([0.0, 0.0, np.deg2rad(roll_deg)])) @ Rwc.T
    return R, -R @ center


def rotation_angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def sample_motion(
    rng: np.random.Generator, depth: float, motion: str | None = None, max_rot_deg: float = 45.0
) -> tuple[np.ndarray, np.ndarray, str]:
    """Pose of a second camera relative to camera 1 (identity) for a scene ``depth`` metres ahead.

    forward: driving/walking (translation mostly along the optical axis, small yaw);
    sideways: lateral step with a partial turn towards the scene; orbit: circling a point of the scene while
    looking at it (up to ``max_rot_deg``); general: random axis rotation and baseline direction.
    """
    motion = motion or MOTIONS[rng.choice(len(MOTIONS), p=[0.25, 0.25, 0.3, 0.2])]
    target = np.array([rng.normal(0, 0.1), rng.normal(0, 0.05), 1.0]) * depth
    roll = rng.normal(0.0, 3.0)
    if motion == "forward":
        b = depth * rng.uniform(0.03, 0.35)
        c = np.array([rng.normal(0, 0.08), rng.normal(0, 0.03), 1.0]) * b
        yaw, pitch = np.deg2rad(rng.normal(0, 6.0)), np.deg2rad(rng.normal(0, 2.0))
        R = angle_axis_to_rotation(np.array([pitch, yaw, np.deg2rad(roll)]))
        return R, -R @ c, motion
    if motion == "sideways":
        b = depth * rng.uniform(0.03, 0.4)
        c = np.array([rng.choice([-1.0, 1.0]), rng.normal(0, 0.15), rng.normal(0, 0.2)]) * b
        look = c + (target - c) * 1.0
        # Turn only part of the way towards the scene point: pure translation is common too.
        look = (1 - rng.uniform(0, 1)) * (c + np.array([0.0, 0.0, depth])) + rng.uniform(0, 1) * look
        R, t = look_at(c, look, roll)
    elif motion == "orbit":
        ang = np.deg2rad(rng.uniform(5.0, max_rot_deg))
        axis = np.array([rng.normal(0, 0.25), 1.0, rng.normal(0, 0.1)])
        Ro = angle_axis_to_rotation(axis / np.linalg.norm(axis) * ang * rng.choice([-1.0, 1.0]))
        c = target + Ro @ (-target) * rng.uniform(0.8, 1.2)
        R, t = look_at(c, target + rng.normal(0, 0.05 * depth, 3), roll)
    else:
        axis = rng.normal(size=3)
        axis[1] *= 2.0  # yaw dominates hand-held and vehicle motion
        R = angle_axis_to_rotation(axis / np.linalg.norm(axis) * np.deg2rad(rng.uniform(2.0, 30.0)))
        d = rng.normal(size=3) * [1.0, 0.3, 1.0]  # cameras stay near eye / vehicle height
        c = d / np.linalg.norm(d) * depth * rng.uniform(0.03, 0.3)
        t = -R @ c
    if rotation_angle_deg(R) > max_rot_deg:  # keep within the requested range
        return sample_motion(rng, depth, motion, max_rot_deg)
    return R, t, motion


Pose = tuple[np.ndarray, np.ndarray]


def sample_wide_baseline(
    rng: np.random.Generator, depth: float, min_baseline: float = 0.15, max_rot_deg: float = 40.0,
    max_rise_m: float = 1.0,
) -> Pose:
    """An orbit or sideways second camera (``sample_motion``) whose centre is at least ``min_baseline``·depth
    from camera 1 and within ``max_rise_m`` of its height: photos of a building taken from along the
    street, at eye height (a wide baseline in metres would otherwise lift cameras or sink them below the
    ground)."""
    while True:
        R, t, _ = sample_motion(rng, depth, ("orbit", "sideways")[int(rng.integers(2))], max_rot_deg)
        c = -R.T @ t
        if np.linalg.norm(c) >= min_baseline * depth and abs(c[1]) <= max_rise_m:
            return R, t


def sample_handheld(rng: np.random.Generator, depth: float, n: int, max_roll_deg: float = 20.0) -> list[Pose]:
    """Poses of ``n`` handheld views of a room: camera 1 at the origin, the others within 3–20 % of the
    depth of it, each aiming near (0, 0, depth), and each turned about its optical axis by its own angle
    in ±``max_roll_deg`` around a common tilt, so that two views differ by up to 2·max_roll_deg in roll."""
    target = np.array([0.0, 0.0, depth])
    tilt = rng.normal(0.0, 8.0)
    poses = []
    for i in range(n):
        c, look = np.zeros(3), target
        if i:
            d = rng.normal(size=3) * [1.0, 0.4, 0.6]  # mostly sideways, little up and down
            c = d / np.linalg.norm(d) * depth * rng.uniform(0.03, 0.2)
            look = target + rng.normal(0.0, 1.0, 3) * np.array([0.15, 0.08, 0.1]) * depth
        poses.append(look_at(c, look, tilt + rng.uniform(-max_roll_deg, max_roll_deg)))
    return poses


def sample_object_orbit(
    rng: np.random.Generator, depth: float, n: int, max_rel_deg: float = 30.0, elevation_deg=(10.0, 45.0)
) -> list[Pose]:
    """Poses of ``n`` views circling a point at (0, 0, depth) from above (a phone moved around an object
    on a table), every two views at most ``max_rel_deg`` apart in rotation. Azimuths span up to
    max_rel_deg; a draw that breaks the bound is redrawn with a narrower span."""
    target = np.array([0.0, 0.0, depth])
    el0 = rng.uniform(*elevation_deg)
    span = float(max_rel_deg)
    while True:
        poses = []
        for _ in range(n):
            az, el = np.deg2rad(rng.uniform(-0.5, 0.5) * span), np.deg2rad(el0 + rng.uniform(-6.0, 6.0))
            c = target + depth * rng.uniform(0.85, 1.15) * np.array(
                [np.sin(az) * np.cos(el), -np.sin(el), -np.cos(az) * np.cos(el)])
            poses.append(look_at(c, target + rng.normal(0.0, 0.03 * depth, 3), rng.normal(0.0, 3.0)))
        if all(rotation_angle_deg(b[0] @ a[0].T) <= max_rel_deg
               for i, a in enumerate(poses) for b in poses[i + 1 :]):
            return poses
        span *= 0.9
