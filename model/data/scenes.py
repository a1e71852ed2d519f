"""Piecewise-planar scenes of `corrmamba data render`: textured planes and boxes in metres (y down, the
scene ahead along +z of the reference camera at the origin).

``make_scene`` draws the original rooms, streets and facades. The render profiles add scenes aimed at the
real cases where the filter loses: ``indoor_scene`` (small rooms whose walls, floor and ceiling are mostly
plain), ``object_scene`` (a few strongly textured boxes on a plain or weakly textured table) and
``facade_scene`` (building fronts with repeated windows) and ``kitchen_scene`` (a table seen from above with
flat printed matter and mugs, cupboards and a tiled backsplash behind it). Every scene puts its centre of interest near
(0, 0, depth), the point the camera samplers of ``model.data.cameras`` aim at.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from model.data.cameras import look_at
from model.data.textures import facade_texture, plain_texture, random_texture, stripe_texture, tile_texture

Texture = Callable[[np.random.Generator, str, tuple[int, int]], np.ndarray]
Scene = tuple[list["Plane"], float, float]  # planes, typical depth, background level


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


def textured_plane(rng, split, P0, U, V, f_px, dist, light, tile_m=None, texture: Texture = random_texture) -> Plane:
    P0, U, V = (np.asarray(a, np.float64) for a in (P0, U, V))
    lu, lv = np.linalg.norm(U), np.linalg.norm(V)
    # Texel density near what the camera resolves at the plane's distance (sharp but not aliased).
    texel = max(dist, 0.5) / f_px * rng.uniform(0.6, 1.6)
    tile = tile_m if tile_m is not None else rng.uniform(1.5, 6.0) * max(dist, 1.0) / 3.0
    wT = int(np.clip(min(lu, tile) / texel, 32, 1400))
    hT = int(np.clip(min(lv, tile) / texel, 32, 1400))
    # Anisotropic texel cap: keep the texture's aspect when one side hits the limit.
    texel = max(texel, min(lu, tile) / wT, min(lv, tile) / hT)
    tex = texture(rng, split, (hT, wT))
    n = np.cross(U, V)
    n /= np.linalg.norm(n)
    shade = 0.35 + 0.65 * abs(float(n @ light))
    return Plane(P0, U, V, tex * shade, texel)


def box_planes(rng, split, center_floor, size, yaw, f_px, light, texture: Texture = random_texture) -> list[Plane]:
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
    return [textured_plane(rng, split, p, u, v, f_px, dist, light, tile_m=max(sx, sy, sz), texture=texture)
            for p, u, v in faces]


def _light(rng: np.random.Generator) -> np.ndarray:
    light = rng.normal(size=3)
    return light / np.linalg.norm(light)


def make_scene(rng: np.random.Generator, split: str, f_px: float) -> Scene:
    """Planes, the typical scene depth (for camera motion) and the background level (sky / darkness)."""
    light = _light(rng)
    kind = rng.choice(["room", "street", "facade"], p=[0.4, 0.3, 0.3])
    if kind == "room":
        return _room(rng, split, f_px, light)
    if kind == "street":
        return _street(rng, split, f_px, light)
    return _facade(rng, split, f_px, light)


def _room(rng, split, f_px, light, dims=((3.0, 9.0), (3.0, 9.0)), surface: Texture = random_texture) -> Scene:
    """Walls, floor and (often) a ceiling with the ``surface`` texture, boxes on the floor, posters."""
    D, W, h, Hr = rng.uniform(*dims[0]), rng.uniform(*dims[1]), rng.uniform(1.0, 1.7), rng.uniform(2.4, 3.4)
    ox = rng.uniform(-0.3, 0.3) * W
    x0, top = ox - W / 2, h - Hr
    P = lambda *a: textured_plane(rng, split, *a, f_px=f_px, dist=D * 0.7, light=light, texture=surface)  # noqa: E731
    planes = [P((x0, top, D), (W, 0, 0), (0, Hr, 0))]  # back wall
    planes.append(P((x0, h, -3), (W, 0, 0), (0, 0, D + 3)))  # floor
    if rng.random() < 0.6:
        planes.append(P((x0, top, -3), (W, 0, 0), (0, 0, D + 3)))  # ceiling
    for xw in (x0, x0 + W):
        if rng.random() < 0.8:
            planes.append(P((xw, top, -3), (0, 0, D + 3), (0, Hr, 0)))  # side walls
    for _ in range(int(rng.integers(1, 5))):
        size = rng.uniform([0.3, 0.3, 0.3], [1.6, 1.5, 1.2])
        cf = (rng.uniform(x0 + 0.5, x0 + W - 0.5), h, rng.uniform(1.5, max(D - 0.5, 1.6)))
        planes += box_planes(rng, split, cf, size, rng.uniform(-0.8, 0.8), f_px, light)
    for _ in range(int(rng.integers(0, 3))):  # posters / pictures just in front of the back wall
        pw, ph = rng.uniform(0.4, 1.5), rng.uniform(0.3, 1.2)
        px, py = rng.uniform(x0, x0 + W - pw), rng.uniform(top, h - ph)
        planes.append(textured_plane(rng, split, (px, py, D - 0.02), (pw, 0, 0), (0, ph, 0), f_px, D, light, pw))
    depth, background = D * rng.uniform(0.5, 0.9), rng.uniform(0.05, 0.3)
    return planes, float(depth), float(background)


def _street(rng, split, f_px, light) -> Scene:
    planes: list[Plane] = []
    h, far = rng.uniform(1.3, 1.9), rng.uniform(60, 120)
    planes.append(textured_plane(rng, split, (-40, h, -5), (80, 0, 0), (0, 0, far + 5), f_px, 6.0, light))
    for side in (-1, 1):
        if rng.random() < 0.85:
            xs = side * rng.uniform(4, 12)
            z = -5.0
            while z < far:
                seg, hgt = rng.uniform(8, 30), rng.uniform(6, 25)
                x = xs + rng.uniform(-0.5, 0.5)
                planes.append(textured_plane(rng, split, (x, h - hgt, z), (0, 0, seg), (0, hgt, 0), f_px,
                                             max(abs(x), z + seg / 2), light))
                z += seg
    if rng.random() < 0.5:
        zf, hgt = rng.uniform(30, 100), rng.uniform(8, 30)
        planes.append(textured_plane(rng, split, (-15, h - hgt, zf), (30, 0, 0), (0, hgt, 0), f_px, zf, light))
    for _ in range(int(rng.integers(1, 5))):
        size = rng.uniform([1.5, 1.2, 1.5], [2.2, 2.5, 5.0])
        cf = (rng.uniform(-5, 5), h, rng.uniform(5, 40))
        planes += box_planes(rng, split, cf, size, rng.uniform(-0.3, 0.3), f_px, light)
    depth, background = rng.uniform(8, 30), rng.uniform(0.6, 0.95)
    return planes, float(depth), float(background)


def _facade(rng, split, f_px, light, wall: Texture | None = None) -> Scene:
    """A building front D metres ahead, the ground, protrusions. ``wall``: a texture that covers the whole
    front (no reflected repeats; e.g. a window grid), else a tiled photograph."""
    D, h = float(np.exp(rng.uniform(np.log(8), np.log(40)))), rng.uniform(1.4, 1.8)
    W, H = D * rng.uniform(1.2, 2.5), D * rng.uniform(0.6, 1.2)
    ang = rng.uniform(-0.5, 0.5)
    u = np.array([math.cos(ang), 0, -math.sin(ang)]) * W
    p0 = np.array([0, h - H, D]) - u / 2
    if wall is None:
        planes = [textured_plane(rng, split, p0, u, (0, H, 0), f_px, D, light)]
    else:
        planes = [textured_plane(rng, split, p0, u, (0, H, 0), f_px, D, light, tile_m=max(W, H), texture=wall)]
    planes.append(textured_plane(rng, split, (-3 * D, h, -5), (6 * D, 0, 0), (0, 0, 2 * D), f_px, D / 3, light))
    for _ in range(int(rng.integers(1, 5))):  # protrusions: porches, columns, kiosks
        size = rng.uniform([0.05, 0.1, 0.05], [0.3, 0.5, 0.2]) * D
        a = rng.uniform(0.1, 0.9)
        cf = p0 + u * a + np.array([0, H, 0]) - np.array([-math.sin(ang), 0, -math.cos(ang)]) * size[2]
        cf[1] = h
        planes += box_planes(rng, split, cf, size, ang, f_px, light)
    depth, background = D, rng.uniform(0.6, 0.95)
    return planes, float(depth), float(background)


# --------------------------------------------------------------------------- profile scenes


def _indoor_surface(rng: np.random.Generator, split: str, size: tuple[int, int]) -> np.ndarray:
    """Mostly plain walls, floors and ceilings; the rest weakly textured photographs."""
    if rng.random() < 0.65:
        return plain_texture(rng, split, size)
    return random_texture(rng, split, size, low_contrast_p=0.6)


def indoor_scene(rng: np.random.Generator, split: str, f_px: float) -> Scene:
    """A kitchen-sized room (2.5–6 m) whose large surfaces are mostly plain; the boxes (cupboards,
    appliances) and posters carry the texture."""
    return _room(rng, split, f_px, _light(rng), dims=((2.5, 6.0), (2.5, 6.0)), surface=_indoor_surface)


def object_scene(rng: np.random.Generator, split: str, f_px: float) -> Scene:
    """One to three strongly textured boxes 0.5–1.5 m ahead on a plain or weakly textured table, sometimes
    a plain wall behind; the main box is centred on (0, 0, depth)."""
    light = _light(rng)
    D = rng.uniform(0.5, 1.5)
    size = D * rng.uniform([0.35, 0.3, 0.3], [0.8, 0.7, 0.7])
    floor = size[1] / 2  # the main box's centre is the orbit target
    textured = functools.partial(random_texture, low_contrast_p=0.0)
    background_tex = plain_texture if rng.random() < 0.6 else functools.partial(random_texture, low_contrast_p=1.0)
    planes = [textured_plane(rng, split, (-4 * D, floor, -3 * D), (8 * D, 0, 0), (0, 0, 8 * D), f_px, D, light,
                             texture=background_tex)]
    if rng.random() < 0.5:
        zw = D * rng.uniform(1.8, 4.0)
        planes.append(textured_plane(rng, split, (-4 * D, floor - 3 * D, zw), (8 * D, 0, 0), (0, 3 * D, 0), f_px, zw,
                                     light, texture=plain_texture))
    planes += box_planes(rng, split, (0.0, floor, D), size, rng.uniform(-0.8, 0.8), f_px, light, texture=textured)
    for _ in range(int(rng.integers(0, 3))):  # companions beside the main object
        s2 = size * rng.uniform(0.4, 0.9, 3)
        ang = rng.uniform(0, 2 * math.pi)
        r = 0.5 * (max(size[0], size[2]) + max(s2[0], s2[2])) * rng.uniform(1.1, 1.6)
        cf = (r * math.cos(ang), floor, D + r * math.sin(ang))
        planes += box_planes(rng, split, cf, s2, rng.uniform(-0.8, 0.8), f_px, light, texture=textured)
    return planes, float(D), float(rng.uniform(0.05, 0.6))


def facade_scene(rng: np.random.Generator, split: str, f_px: float) -> Scene:
    """A building front covered by a window grid (``facade_texture``), often with a second front at a
    corner: repeated structures whose descriptors look alike."""
    light = _light(rng)
    planes, D, background = _facade(rng, split, f_px, light, wall=facade_texture)
    if rng.random() < 0.6:  # a second front at a corner, coming towards the cameras
        front = planes[0]
        corner = front.P0 + (front.U if rng.random() < 0.5 else 0.0)
        ang = math.atan2(-front.U[2], front.U[0]) + math.pi / 2 + rng.uniform(-0.4, 0.4)
        d = np.array([math.cos(ang), 0.0, -math.sin(ang)])
        W2, H2 = D * rng.uniform(0.3, 0.8), D * rng.uniform(0.5, 1.2)
        base = corner + front.V  # on the ground
        planes.append(textured_plane(rng, split, base - np.array([0, H2, 0]), d * W2, (0, H2, 0), f_px, D, light,
                                     tile_m=max(W2, H2), texture=facade_texture))
    return planes, D, background


def kitchen_scene(rng: np.random.Generator, split: str, f_px: float) -> Scene:
    """A kitchen seen from eye height, looking down at a table (like 7-Scenes' "redkitchen").

    Built upright (camera at the origin, y down, floor at eye height), then turned so that the point of
    interest, on the table or the counter behind it, lies on the optical axis at (0, 0, depth):
    - a table 0.75 m high whose weakly textured top carries flat printed matter (magazines, papers: strongly
      textured quads nearly in its plane) and a few mugs;
    - behind it a counter: plain cupboard fronts below, a dark top with textured boxes (books, frames),
      a tiled backsplash (a repeated grid, like the facades' windows) and a plain wall with pictures;
    - often a side wall and chair backs: thin structures at a depth step from the table;
    - a striped carpet on most floors (``stripe_texture``), whose matches shift by whole periods.
    """
    light = _light(rng)
    eye = rng.uniform(1.35, 1.7)
    table_y = eye - rng.uniform(0.72, 0.78)
    z0, length, width, xc = rng.uniform(0.2, 0.6), rng.uniform(1.0, 2.0), rng.uniform(0.8, 1.6), rng.uniform(-0.4, 0.4)
    zc = z0 + length + rng.uniform(0.6, 1.8)  # cupboard fronts
    room_w = rng.uniform(3.0, 5.0)
    x0 = xc - room_w / 2
    counter_y, splash_y, top_y = eye - 0.9, eye - 1.5, eye - 2.5
    printed = functools.partial(random_texture, low_contrast_p=0.0)

    def quad(P0, U, V, dist, texture, tile_m=None) -> Plane:
        return textured_plane(rng, split, P0, U, V, f_px, dist, light, tile_m=tile_m, texture=texture)

    wood = functools.partial(random_texture, low_contrast_p=0.8)
    floor = stripe_texture if rng.random() < 0.6 else plain_texture  # a striped carpet, or a plain floor
    planes = [quad((x0, eye, -1.0), (room_w, 0, 0), (0, 0, zc + 2.0), eye, floor, tile_m=max(room_w, zc + 2.0))]
    planes.append(quad((xc - width / 2, table_y, z0), (width, 0, 0), (0, 0, length), z0 + length / 2, wood))
    planes.append(quad((xc - width / 2, table_y, z0), (width, 0, 0), (0, 0.05, 0), z0, wood))  # top's edge
    for k in range(int(rng.integers(2, 7))):  # magazines and papers, a hair above the top (no z-fight)
        mw, ml, yaw = rng.uniform(0.2, 0.3), rng.uniform(0.27, 0.4), rng.uniform(-np.pi, np.pi)
        u = np.array([math.cos(yaw), 0.0, math.sin(yaw)])
        v = np.array([-u[2], 0.0, u[0]])
        cx, cz = rng.uniform(xc - width / 2 + 0.15, xc + width / 2 - 0.15), rng.uniform(z0 + 0.15, z0 + length - 0.15)
        p0 = np.array([cx, table_y - 0.002 * (k + 1), cz]) - u * mw / 2 - v * ml / 2
        planes.append(quad(p0, u * mw, v * ml, float(np.hypot(cz, eye - table_y)), printed, tile_m=max(mw, ml)))
    for _ in range(int(rng.integers(0, 4))):  # mugs and tins
        s = rng.uniform(0.07, 0.13)
        cf = (rng.uniform(xc - width / 2 + 0.1, xc + width / 2 - 0.1), table_y,
              rng.uniform(z0 + 0.1, z0 + length - 0.1))
        planes += box_planes(rng, split, cf, (s, s * rng.uniform(0.9, 1.4), s), rng.uniform(-0.8, 0.8), f_px, light,
                             texture=printed)
    planes.append(quad((x0, counter_y, zc), (room_w, 0, 0), (0, eye - counter_y, 0), zc, plain_texture))  # cupboards
    planes.append(quad((x0, counter_y, zc), (room_w, 0, 0), (0, 0, 0.6), zc, plain_texture))  # counter top
    rows = int(round((counter_y - splash_y) / rng.uniform(0.07, 0.16)))
    tiles = functools.partial(tile_texture, grid=(rows, max(2, int(round(rows * room_w / (counter_y - splash_y))))))
    planes.append(quad((x0, splash_y, zc + 0.6), (room_w, 0, 0), (0, counter_y - splash_y, 0), zc, tiles,
                       tile_m=room_w))
    planes.append(quad((x0, top_y, zc + 0.6), (room_w, 0, 0), (0, splash_y - top_y, 0), zc, plain_texture))
    for _ in range(int(rng.integers(0, 3))):  # pictures and a screen on the wall above the tiles
        pw, ph = rng.uniform(0.3, 1.0), rng.uniform(0.25, 0.7)
        px, py = rng.uniform(x0, x0 + room_w - pw), rng.uniform(top_y, splash_y - ph)
        planes.append(quad((px, py, zc + 0.58), (pw, 0, 0), (0, ph, 0), zc, printed, tile_m=pw))
    for _ in range(int(rng.integers(2, 6))):  # books, boxes, frames on the counter
        size = rng.uniform([0.05, 0.15, 0.05], [0.4, 0.45, 0.3])
        cf = (rng.uniform(x0 + 0.3, x0 + room_w - 0.3), counter_y, zc + rng.uniform(0.15, 0.45))
        planes += box_planes(rng, split, cf, size, rng.uniform(-0.6, 0.6), f_px, light, texture=printed)
    if rng.random() < 0.6:
        xw = x0 if rng.random() < 0.5 else x0 + room_w
        planes.append(quad((xw, top_y, -1.0), (0, 0, zc + 1.6), (0, eye - top_y, 0), zc / 2, plain_texture))
    for _ in range(int(rng.integers(0, 3))):  # chair backs standing at the table's sides
        side = rng.choice([-1.0, 1.0])
        cf = (xc + side * (width / 2 + 0.25), table_y + 0.3, rng.uniform(z0 + 0.2, z0 + length - 0.2))
        planes += box_planes(rng, split, cf, (0.04, 0.45, 0.42), 0.0, f_px, light, texture=wood)
    if rng.random() < 0.6:
        target = np.array([rng.uniform(xc - width / 3, xc + width / 3), table_y, z0 + length * rng.uniform(0.3, 0.8)])
    else:
        target = np.array([rng.uniform(x0 + 0.5, x0 + room_w - 0.5), rng.uniform(splash_y, counter_y), zc + 0.3])
    R, _ = look_at(np.zeros(3), target)
    turned = [Plane(R @ p.P0, R @ p.U, R @ p.V, p.tex, p.texel) for p in planes]
    return turned, float(np.linalg.norm(target)), float(rng.uniform(0.05, 0.3))
