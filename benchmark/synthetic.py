"""Synthetic scenes with exactly known cameras, for the tests of every stage.

The world is a closed, axis-aligned room (world z up, floor at z = 0) with a few axis-aligned
boxes standing on its floor. Every face carries its own texture: a mosaic of randomly cropped,
flipped and tinted tiles of natural photographs (bundled with scikit-image), with random discs,
polygons and lines over them and a little fine noise, so that images have the uneven statistics
of real scenes and no patch is a copy of another. Images
are rendered by casting one ray per pixel against the boxes' slabs in numpy, so poses,
intrinsics and per-pixel depth are exact.

Pixel convention: the centre of pixel column i, row j has the continuous pixel coordinates
(i + 0.5, j + 0.5), and the principal point is the image centre (W / 2, H / 2). `geometry.project`
gives coordinates in this convention: a world point that projects to (x, y) is seen in pixel
(floor(x), floor(y)).

A seed fixes the world (textures and boxes); the trajectory kind only chooses the cameras, so
scenes of one seed with different trajectories share their world coordinates. The turntable is
the exception: an object of three boxes turns in front of a still camera in the room, and its
reference poses are the camera's in the object's frame, where the camera orbits the object and
the room turns. Each frame renders the object alone from the camera's pose in its frame and the
room from the still camera, and keeps the nearer hit of each pixel's ray.
"""

from __future__ import annotations

import argparse
import functools
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Optional

import numpy as np
from PIL import Image, ImageDraw

from ace0_core.common.errors import Ace0Error, exit_on_user_error
from ace0_core.common.geometry import Intrinsics, c2w_to_nerfstudio, default_focal, make_pose

ROOM = np.array([[-3.5, -2.8, 0.0], [3.5, 2.8, 2.8]])
"""The room's inner bounds (min, max) in metres, world z up."""

TRAJECTORIES = ("orbit", "walk", "random", "turntable")

# 128 texels per metre is about one texel per pixel for a wall 2 m away at 320 x 240; the
# turntable's object, about 1.3 m from its camera, gets twice as many.
_TEXELS_PER_METRE = 128.0
_OBJECT_TEXELS_PER_METRE = 256.0
# Mip levels keep far, oblique surfaces from aliasing (level l has 2^-l of the texels).
_MIP_LEVELS = 5
# The orbit's ellipse (semi-axes in x and y); central boxes stay well inside it and the corner
# and wall boxes outside it, so orbiting cameras never enter a box.
_ELLIPSE = np.array([2.4, 1.8])
_LIGHT = np.array([0.35, 0.5, 0.8]) / np.linalg.norm([0.35, 0.5, 0.8])

# The turntable's object in its own frame (origin on its vertical axis, at mid-height): a base,
# a tall block and a small block on it, so that it has depth and no symmetry. Its swept cylinder
# (0.5 m around the axis) at TURNTABLE_CENTRE keeps clear of the camera, the near wall's box and
# the central boxes (within 0.8 m of the room's centre) of every seed.
_TURNTABLE_BOXES = np.array(
    [
        [[-0.40, -0.30, -0.40], [0.40, 0.30, 0.00]],
        [[-0.30, -0.22, 0.00], [0.12, 0.18, 0.38]],
        [[0.16, -0.05, 0.00], [0.40, 0.25, 0.22]],
    ]
)
TURNTABLE_CENTRE = np.array([-1.5, 0.0, 1.0])
"""Where the turntable's object turns in the room: its centre, on its vertical axis."""
_TURNTABLE_EYE = np.array([-2.85, 0.0, 1.5])
# Seen from above, the object's base is nearer and larger than its top: aiming a little below
# its centre puts it in the middle of the frame.
_TURNTABLE_TARGET = TURNTABLE_CENTRE - [0.0, 0.0, 0.14]


@dataclass(frozen=True, eq=False)
class SyntheticWorld:
    """A textured room with boxes on its floor (or boxes alone), rendered by analytic ray casting."""

    room: Optional[np.ndarray]
    """Inner bounds of the room, (2, 3): min and max corner; None for boxes in empty space."""
    boxes: np.ndarray
    """Boxes (B, 2, 3), on the room's floor if there is one: min and max corner of each."""
    _face_id: np.ndarray = field(repr=False)
    """(1 + B, 3, 2) face index of object (0 = room, -1 without one), normal axis, side (0 = min, 1 = max)."""
    _face_axes: np.ndarray = field(repr=False)
    """(F, 3) normal axis and the two tangent axes of each face."""
    _face_origin: np.ndarray = field(repr=False)
    """(F, 2) the face's min corner along its two tangent axes, in metres."""
    _texels: np.ndarray = field(repr=False)
    """(T, 3) float32 RGB in [0, 1]: every face's texture at every mip level, flattened."""
    _tex_offset: np.ndarray = field(repr=False)
    """(L, F) index of each texture's first texel in `_texels`."""
    _tex_size: np.ndarray = field(repr=False)
    """(L, F, 2) width and height of each texture."""
    texels_per_metre: float = _TEXELS_PER_METRE
    """Texture resolution of every face."""

    def cast(self, origin: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest hit of rays from one `origin` (3,) inside the room along `dirs` (P, 3).

        Returns (t (P,), face (P,) int) with the hit point at origin + t * dirs; without a room,
        t = inf and face = -1 where a ray meets no box.
        """
        safe = np.where(np.abs(dirs) < 1e-12, 1e-12, dirs)
        inv = 1.0 / safe
        rows = np.arange(len(dirs))
        positive = (safe > 0).astype(np.int64)  # (P, 3): a ray moving + leaves through max sides

        if self.room is None:
            t, face = np.full(len(dirs), np.inf), np.full(len(dirs), -1)
        else:
            # From inside, a ray meets the room where it leaves the room's slab.
            room_exit = np.maximum((self.room[0] - origin) * inv, (self.room[1] - origin) * inv)  # (P, 3)
            axis = room_exit.argmin(axis=1)
            t = room_exit[rows, axis]
            face = self._face_id[0, axis, positive[rows, axis]]

        t_low = (self.boxes[:, None, 0] - origin) * inv  # (B, P, 3)
        t_high = (self.boxes[:, None, 1] - origin) * inv
        t_enter, t_exit = np.minimum(t_low, t_high), np.maximum(t_low, t_high)
        near = t_enter.max(axis=2)  # (B, P)
        far = t_exit.min(axis=2)
        near = np.where((near <= far) & (near > 0.0), near, np.inf)
        box = near.argmin(axis=0)
        t_box = near[box, rows]
        box_axis = t_enter[box, rows].argmax(axis=1)
        box_face = self._face_id[1 + box, box_axis, 1 - positive[rows, box_axis]]
        closer = t_box < t
        return np.where(closer, t_box, t), np.where(closer, box_face, face)

    def render(self, c2w: np.ndarray, intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
        """Render one view: -> (image (H, W, 3) uint8 RGB, depth (H, W) float32, z in camera).

        Without a room, pixels that see no box are black with depth inf.
        """
        c2w = np.asarray(c2w, dtype=np.float64)
        w, h = intrinsics.width, intrinsics.height
        xs, ys = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
        rays = camera_rays(xs.ravel(), ys.ravel(), intrinsics)  # (P, 3), z = 1
        dirs = rays @ c2w[:3, :3].T
        origin = c2w[:3, 3]
        t, face = self.cast(origin, dirs)  # t is the camera z, as the rays have z = 1
        hit = face >= 0
        colour = np.zeros((len(t), 3))
        colour[hit] = self._shade(origin, dirs[hit], t[hit], face[hit], intrinsics)
        image = np.clip(np.rint(colour * 255.0), 0, 255).astype(np.uint8).reshape(h, w, 3)
        return image, t.astype(np.float32).reshape(h, w)

    def _shade(
        self, origin: np.ndarray, dirs: np.ndarray, t: np.ndarray, face: np.ndarray, intrinsics: Intrinsics
    ) -> np.ndarray:
        """Colours (P, 3) in [0, 1] of the hits at origin + t * dirs on `face`, (P,) each."""
        points = origin + t[:, None] * dirs
        rows = np.arange(len(t))

        normal_axis, u_axis, v_axis = self._face_axes[face].T
        u = (points[rows, u_axis] - self._face_origin[face, 0]) * self.texels_per_metre
        v = (points[rows, v_axis] - self._face_origin[face, 1]) * self.texels_per_metre
        # Texels one pixel spans: depth / focal along the view, stretched by obliquity.
        cos = np.abs(dirs[rows, normal_axis]) / np.linalg.norm(dirs, axis=1)
        focal = np.sqrt(intrinsics.fx * intrinsics.fy)
        footprint = t * self.texels_per_metre / focal / np.sqrt(np.maximum(cos, 0.05))
        level = np.clip(np.rint(np.log2(np.maximum(footprint, 1.0))), 0, _MIP_LEVELS - 1).astype(np.int64)
        return self._sample(level, face, u, v)

    def _sample(self, level: np.ndarray, face: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Bilinear texture lookup at level-0 texel coordinates (u, v), (P,) each -> (P, 3)."""
        scale = 0.5**level
        # Level l averages 2^l x 2^l texels of level 0, so its texel centres sit half a block in.
        u = (u + 0.5) * scale - 0.5
        v = (v + 0.5) * scale - 0.5
        width, height = self._tex_size[level, face].T
        u = np.clip(u, 0.0, width - 1.0)
        v = np.clip(v, 0.0, height - 1.0)
        u0, v0 = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
        u1, v1 = np.minimum(u0 + 1, width - 1), np.minimum(v0 + 1, height - 1)
        fu, fv = (u - u0)[:, None], (v - v0)[:, None]
        base = self._tex_offset[level, face]
        tex = self._texels
        top = tex[base + v0 * width + u0] * (1 - fu) + tex[base + v0 * width + u1] * fu
        bottom = tex[base + v1 * width + u0] * (1 - fu) + tex[base + v1 * width + u1] * fu
        return top * (1 - fv) + bottom * fv


def camera_rays(x: np.ndarray, y: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """Camera-frame ray directions (..., 3) with z = 1 through continuous pixel coordinates (x, y)."""
    x, y = np.broadcast_arrays(np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64))
    return np.stack([(x - intrinsics.cx) / intrinsics.fx, (y - intrinsics.cy) / intrinsics.fy, np.ones_like(x)], -1)


# --- the world -----------------------------------------------------------------------------


def _upsampled_noise(rng: np.random.Generator, width: int, height: int, cell: float) -> np.ndarray:
    """Smooth colour value noise (height, width, 3) in [-1, 1] with features about `cell` texels wide."""
    gw, gh = int(np.ceil(width / cell)) + 1, int(np.ceil(height / cell)) + 1
    grid = rng.uniform(-1.0, 1.0, (3, gh, gw)).astype(np.float32)
    return np.stack(
        [np.asarray(Image.fromarray(g).resize((width, height), Image.Resampling.BICUBIC)) for g in grid], -1
    )


def _random_colour(rng: np.random.Generator) -> tuple[int, int, int]:
    # No near-black: fine noise cannot show on a colour clipped at zero.
    return tuple(int(c) for c in rng.integers(24, 256, 3))


# Natural photographs bundled with scikit-image (public domain / CC0), loaded at run time:
# their non-uniform statistics (objects, edges, flat and busy parts) behave like real scenes,
# where procedural noise looks alike everywhere and lets a regressor hallucinate geometry.
_PHOTOS = (
    "astronaut",
    "coffee",
    "chelsea",
    "rocket",
    "hubble_deep_field",
    "retina",
    "immunohistochemistry",
    "brick",
    "grass",
    "gravel",
    "coins",
    "camera",
    "page",
    "text",
    "moon",
    "cell",
    "colorwheel",
)


@functools.lru_cache(maxsize=1)
def _photos() -> tuple[np.ndarray, ...]:
    import skimage.data

    out = []
    for name in _PHOTOS:
        image = np.asarray(getattr(skimage.data, name)(), dtype=np.float32)
        image = image / 255.0 if image.max() > 1.5 else image
        if image.ndim == 2:
            image = np.repeat(image[..., None], 3, axis=2)
        out.append(np.ascontiguousarray(image[..., :3]))
    return tuple(out)


def _face_texture(rng: np.random.Generator, width: int, height: int, brightness: float) -> np.ndarray:
    """One face's texture (height, width, 3) float32 in [0, 1]: photo mosaic, shapes, fine noise."""
    photos = _photos()
    base = np.empty((height, width, 3), np.float32)
    # Tiles of different photos, each a random crop, flip and tint: unique everywhere.
    tile = int(rng.integers(160, 260))
    for y0 in range(0, height, tile):
        for x0 in range(0, width, tile):
            h, w = min(tile, height - y0), min(tile, width - x0)
            photo = photos[int(rng.integers(len(photos)))]
            ph, pw = photo.shape[:2]
            side = int(rng.integers(min(ph, pw) // 3, min(ph, pw) + 1))
            py, px = int(rng.integers(0, ph - side + 1)), int(rng.integers(0, pw - side + 1))
            crop = photo[py : py + side, px : px + side]
            if rng.random() < 0.5:
                crop = crop[:, ::-1]
            crop = (
                np.asarray(
                    Image.fromarray((crop * 255).astype(np.uint8)).resize((tile, tile), Image.Resampling.BILINEAR),
                    dtype=np.float32,
                )
                / 255.0
            )
            tint = rng.uniform(0.6, 1.2, 3).astype(np.float32)
            base[y0 : y0 + h, x0 : x0 + w] = np.clip(crop[:h, :w] * tint, 0, 1)
    canvas = Image.fromarray(np.clip(base * 255.0, 0, 255).astype(np.uint8))
    draw = ImageDraw.Draw(canvas)

    # A few shapes across tile borders, so no straight seams dominate.
    count = max(4, width * height // 6000)
    radii = np.sort(np.exp(rng.uniform(np.log(4.0), np.log(40.0), count)))[::-1]
    for r in radii:
        cx, cy = rng.uniform(-r, width + r), rng.uniform(-r, height + r)
        kind = rng.integers(0, 3)
        if kind == 0:
            rx, ry = r, r * rng.uniform(0.4, 1.0)
            draw.ellipse([cx - rx, cy - ry, cx + rx, cy + ry], fill=_random_colour(rng))
        elif kind == 1:
            corners = int(rng.integers(3, 6))
            angles = np.sort(rng.uniform(0.0, 2 * np.pi, corners))
            lengths = r * rng.uniform(0.5, 1.0, corners)
            draw.polygon(
                [(cx + length * np.cos(a), cy + length * np.sin(a)) for a, length in zip(angles, lengths)],
                fill=_random_colour(rng),
            )
        else:
            a = rng.uniform(0.0, np.pi)
            dx, dy = 1.5 * r * np.cos(a), 1.5 * r * np.sin(a)
            draw.line([(cx - dx, cy - dy), (cx + dx, cy + dy)], fill=_random_colour(rng), width=int(rng.integers(1, 5)))

    texture = np.asarray(canvas, dtype=np.float32) / 255.0
    # Fine noise leaves no perfectly flat patch (the photos have some).
    for cell, amplitude in ((8, 0.06), (3, 0.03)):
        noise = _upsampled_noise(rng, width, height, cell)
        texture = texture + amplitude * (noise + noise.mean(axis=2, keepdims=True))
    return np.clip(texture * brightness, 0.0, 1.0)


def _halved(texture: np.ndarray) -> np.ndarray:
    """The next mip level: 2 x 2 texel averages, the edge repeated for odd sizes."""
    h, w = texture.shape[:2]
    padded = np.pad(texture, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge")
    return padded.reshape(padded.shape[0] // 2, 2, padded.shape[1] // 2, 2, 3).mean(axis=(1, 3))


def _boxes(rng: np.random.Generator) -> np.ndarray:
    """(B, 2, 3) boxes on the floor: two near the centre, two in corners, one against a wall."""
    boxes = []
    for offset, half_max in ((0.25, 0.4), (0.55, 0.22)):
        centre = rng.uniform(-offset, offset, 2)
        half = rng.uniform(0.6 * half_max, half_max, 2)
        boxes.append((centre - half, centre + half, rng.uniform(0.45, 1.0)))
    corners = rng.choice(4, size=2, replace=False)
    for corner in corners:
        sign = np.array([1.0 if corner & 1 else -1.0, 1.0 if corner & 2 else -1.0])
        size = rng.uniform(0.5, 0.9, 2)
        outer = sign * ROOM[1, :2]
        boxes.append(
            (np.minimum(outer, outer - sign * size), np.maximum(outer, outer - sign * size), rng.uniform(0.4, 1.2))
        )
    wall_x = ROOM[1, 0] * rng.choice([-1.0, 1.0])
    y = rng.uniform(-1.0, 1.0)
    depth, half_width = 0.6, rng.uniform(0.3, 0.5)
    x_in = wall_x - np.sign(wall_x) * depth
    boxes.append(
        (
            np.array([min(wall_x, x_in), y - half_width]),
            np.array([max(wall_x, x_in), y + half_width]),
            rng.uniform(0.3, 0.7),
        )
    )
    return np.array([[[lo[0], lo[1], 0.0], [hi[0], hi[1], top]] for lo, hi, top in boxes])


@functools.lru_cache(maxsize=2)
def make_world(seed: int = 0) -> SyntheticWorld:
    """The textured room with boxes of `seed` (cached: building the textures is the slow part)."""
    rng = np.random.default_rng([seed, 0])
    return _textured_world(rng, ROOM.copy(), _boxes(rng))


def _textured_world(
    rng: np.random.Generator,
    room: Optional[np.ndarray],
    boxes: np.ndarray,
    texels_per_metre: float = _TEXELS_PER_METRE,
) -> SyntheticWorld:
    """A world of `room` (2, 3) or None and `boxes` (B, 2, 3), every face with its own texture."""
    objects = [(0, room)] if room is not None else []
    objects += [(1 + b, box) for b, box in enumerate(boxes)]
    face_id = np.full((1 + len(boxes), 3, 2), -1, dtype=np.int64)
    axes, origins, textures = [], [], []
    for obj, (low, high) in objects:
        for normal_axis in range(3):
            u_axis, v_axis = [a for a in range(3) if a != normal_axis]
            for side in range(2):
                # The room's faces are seen from inside, a box's from outside.
                outward = (1.0 if side else -1.0) * (-1.0 if obj == 0 else 1.0)
                normal = np.zeros(3)
                normal[normal_axis] = outward
                brightness = 0.72 + 0.2 * max(0.0, float(normal @ _LIGHT)) + rng.uniform(0.0, 0.08)
                size = np.ceil((high - low)[[u_axis, v_axis]] * texels_per_metre).astype(int) + 1
                face_id[obj, normal_axis, side] = len(textures)
                axes.append((normal_axis, u_axis, v_axis))
                origins.append(low[[u_axis, v_axis]])
                textures.append(_face_texture(rng, int(size[0]), int(size[1]), brightness))

    levels = [textures]
    for _ in range(_MIP_LEVELS - 1):
        levels.append([_halved(t) for t in levels[-1]])
    sizes = np.array([[(t.shape[1], t.shape[0]) for t in level] for level in levels], dtype=np.int64)
    counts = sizes.prod(axis=2).ravel()
    offsets = (np.cumsum(counts) - counts).reshape(sizes.shape[:2])
    texels = np.concatenate([t.reshape(-1, 3) for level in levels for t in level]).astype(np.float32)
    arrays = (room, boxes, face_id, np.array(axes), np.array(origins), texels, offsets, sizes)
    for array in arrays:
        if array is not None:
            array.flags.writeable = False  # the caches share worlds between callers
    return SyntheticWorld(*arrays, texels_per_metre=texels_per_metre)


# --- trajectories --------------------------------------------------------------------------


def look_at(eyes: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """Camera-to-world poses (N, 4, 4) of cameras at `eyes` (N, 3) looking at `targets` (N, 3), world z up."""
    forward = targets - eyes
    forward /= np.linalg.norm(forward, axis=1, keepdims=True)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right, axis=1, keepdims=True)
    down = np.cross(forward, right)
    return make_pose(np.stack([right, down, forward], axis=2), eyes)


def _arc(n: int, rng: np.random.Generator, arc_deg: float) -> np.ndarray:
    """`n` angles (radians) evenly over `arc_deg` from a random start; a full circle ends a step short of it."""
    full = arc_deg >= 360.0
    steps = np.arange(n) / (n if full or n == 1 else n - 1)
    return rng.uniform(0.0, 2 * np.pi) + np.radians(arc_deg) * steps


def _orbit(n: int, rng: np.random.Generator, arc_deg: float) -> np.ndarray:
    """Cameras on the ellipse looking at the room's centre, height gently varying."""
    angle = _arc(n, rng, arc_deg)
    eyes = np.stack([_ELLIPSE[0] * np.cos(angle), _ELLIPSE[1] * np.sin(angle), 1.5 + 0.15 * np.sin(3 * angle)], 1)
    targets = np.tile([0.0, 0.0, 0.8], (n, 1))
    return look_at(eyes, targets)


def _walk(n: int, rng: np.random.Generator) -> np.ndarray:
    """A walk along the room's long axis beside the central boxes, turning in, yaw and pitch swaying."""
    side = rng.choice([-1.0, 1.0])
    progress = np.linspace(0.0, 1.0, n)
    phase = rng.uniform(0.0, 2 * np.pi)
    wave = np.sin(3 * np.pi * progress + phase)
    eyes = np.stack([-2.9 + 4.0 * progress, side * 1.3 + 0.1 * wave, 1.5 + 0.03 * np.sin(8 * np.pi * progress)], 1)
    # Turning toward the room's middle keeps the central boxes in view and the end wall far.
    yaw = np.radians(12.0) * wave - side * np.radians(5.0 + 35.0 * progress)
    pitch = np.radians(-8.0 + 3.0 * np.cos(3 * np.pi * progress + phase))
    forward = np.stack([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)], 1)
    return look_at(eyes, eyes + forward)


def _random(n: int, rng: np.random.Generator, boxes: np.ndarray) -> np.ndarray:
    """Random cameras around the central boxes looking at random points near the centre.

    Each camera's angle around the room is jittered within its own 1/n of the circle, so that
    consecutive views stay neighbours and share much of what they see.
    """
    eyes = []
    start = rng.uniform(0.0, 2 * np.pi)
    while len(eyes) < n:
        angle = start + 2 * np.pi * (len(eyes) + rng.uniform(-0.4, 0.4)) / n
        scale = rng.uniform(0.8, 1.2)
        xy = np.clip(scale * _ELLIPSE * [np.cos(angle), np.sin(angle)], -ROOM[1, :2] + 0.5, ROOM[1, :2] - 0.5)
        if np.any(np.all((xy > boxes[:, 0, :2] - 0.4) & (xy < boxes[:, 1, :2] + 0.4), axis=1)):
            continue
        eyes.append([xy[0], xy[1], rng.uniform(1.1, 1.8)])
    targets = rng.uniform([-0.5, -0.4, 0.6], [0.5, 0.4, 1.1], (n, 3))
    return look_at(np.array(eyes), targets)


TURNTABLE_CAMERA = look_at(_TURNTABLE_EYE[None], _TURNTABLE_TARGET[None])[0]
"""The turntable's still camera in the room (4, 4), looking down a little at the object."""
TURNTABLE_CAMERA.flags.writeable = False


def _turntable(n: int, rng: np.random.Generator, arc_deg: float) -> np.ndarray:
    """The still camera's poses in the frame of the object, which turns by `arc_deg` about its axis.

    The object frame is the room's, moved to TURNTABLE_CENTRE and turned with the object: the
    object turning by +angle about world z puts the camera at -angle about the object's axis.
    """
    angle = -_arc(n, rng, arc_deg)
    cos, sin, zero, one = np.cos(angle), np.sin(angle), np.zeros(n), np.ones(n)
    turn = np.stack([cos, -sin, zero, sin, cos, zero, zero, zero, one], 1).reshape(n, 3, 3)
    camera = TURNTABLE_CAMERA.copy()
    camera[:3, 3] -= TURNTABLE_CENTRE
    return make_pose(turn, np.zeros((n, 3))) @ camera


@functools.lru_cache(maxsize=2)
def _turntable_object(seed: int) -> SyntheticWorld:
    """The turntable's object of `seed` alone, in its own frame.

    Its faces' shading follows their normals in that frame, as under a light turning with the
    object: each face keeps its colours in every frame, as an SfM or ACE0 pipeline assumes.
    """
    return _textured_world(np.random.default_rng([seed, 3]), None, _TURNTABLE_BOXES.copy(), _OBJECT_TEXELS_PER_METRE)


def _render_turntable(
    room: SyntheticWorld, subject: SyntheticWorld, poses: np.ndarray, intrinsics: Intrinsics
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Views of `subject` at `poses` (N, 4, 4) in its frame over the still room -> (image, depth, mask) each.

    Both renders cast the same camera rays, so the nearer of their depths is the one surface seen.
    """
    background, background_depth = room.render(TURNTABLE_CAMERA, intrinsics)
    views = []
    for pose in poses:
        image, depth = subject.render(pose, intrinsics)
        mask = depth < background_depth
        views.append((np.where(mask[..., None], image, background), np.where(mask, depth, background_depth), mask))
    return views


# --- scenes --------------------------------------------------------------------------------


@dataclass
class SyntheticScene:
    """Rendered images with their exact poses, intrinsics and depth, sorted by name."""

    names: list[str]
    """Image file names, e.g. "frame_000.png", unique and sorted."""
    images: list[np.ndarray]
    """RGB images, each (H, W, 3) uint8."""
    depths: list[np.ndarray]
    """Depth (z in camera, metres) of every pixel, each (H, W) float32."""
    c2w: np.ndarray
    """Camera-to-world poses (N, 4, 4), OpenCV camera axes (the engine's convention)."""
    intrinsics: Intrinsics
    """The one pinhole camera of every image."""
    bounds: np.ndarray
    """The scene's bounding box (2, 3): min and max corner (the room, or a turntable's object)."""
    trajectory_index: np.ndarray
    """(N,) int: where each image lies along the camera path (0 = first)."""
    world: SyntheticWorld = field(repr=False)
    """The world the images show (a turntable's object alone); `world.render` renders further views of it."""
    masks: Optional[list[np.ndarray]] = None
    """A turntable's object in each image, (H, W) bool; None for the other trajectories."""

    def __len__(self) -> int:
        return len(self.names)

    def point_at(self, i: int, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """World points (..., 3) seen in image `i` at pixel column `x`, row `y` (ints or int arrays).

        The point lies on the ray through the pixel's centre (x + 0.5, y + 0.5) at the pixel's depth.
        """
        x, y = np.asarray(x), np.asarray(y)
        depth = self.depths[i][y, x].astype(np.float64)
        cam = camera_rays(x + 0.5, y + 0.5, self.intrinsics) * depth[..., None]
        return cam @ self.c2w[i, :3, :3].T + self.c2w[i, :3, 3]


def make_scene(
    num_images: int = 30,
    width: int = 320,
    height: int = 240,
    trajectory: str = "orbit",
    seed: int = 0,
    focal: Optional[float] = None,
    arc_deg: float = 360.0,
    shuffle: bool = False,
) -> SyntheticScene:
    """Render `num_images` views of the world of `seed` along a camera path.

    trajectory: "orbit" (an ellipse around the central boxes, looking in; `arc_deg` of it),
    "walk" (forward along the room with gentle yaw), "random" (random places around the centre,
    looking at random points near it), "turntable" (a still camera in the room and an object of
    three boxes in front of it, turning by `arc_deg` about its vertical axis; the poses, `bounds`
    and `world` are the object's, in its frame, and `masks` mark it). focal defaults to
    `geometry.default_focal(width, height)`.
    shuffle: name the images in a seeded random order, so that sorted names are not the path.

    A narrow field of view that a reconstruction can still pose: `focal=3 * default_focal(w, h)`
    (22 degrees across at 4:3) on `arc_deg=90` of the orbit with 20 to 30 views.
    """
    if trajectory not in TRAJECTORIES:
        raise Ace0Error(f"unknown trajectory {trajectory!r}; choose one of {', '.join(TRAJECTORIES)}")
    if num_images < 1 or width < 1 or height < 1:
        raise Ace0Error(f"need at least one image of at least 1x1 pixels, got {num_images} of {width}x{height}")
    world = make_world(seed)
    rng = np.random.default_rng([seed, 1])
    if trajectory == "orbit":
        path = _orbit(num_images, rng, arc_deg)
    elif trajectory == "walk":
        path = _walk(num_images, rng)
    elif trajectory == "random":
        path = _random(num_images, rng, world.boxes)
    else:
        path = _turntable(num_images, rng, arc_deg)
    intrinsics = Intrinsics.centered(default_focal(width, height) if focal is None else focal, width, height)

    name_of_step = np.arange(num_images)
    if shuffle and num_images > 1:
        name_of_step = np.random.default_rng([seed, 2]).permutation(num_images)
        if np.all(name_of_step == np.arange(num_images)):
            name_of_step = np.roll(name_of_step, 1)
    order = np.argsort(name_of_step)  # image j (by name) is step order[j] of the path
    digits = max(3, len(str(num_images - 1)))
    if trajectory == "turntable":
        subject = _turntable_object(seed)
        views = _render_turntable(world, subject, path[order], intrinsics)
        bounds = np.stack([subject.boxes[:, 0].min(axis=0), subject.boxes[:, 1].max(axis=0)])
        world, masks = subject, [mask for _, _, mask in views]
    else:
        views = [world.render(path[step], intrinsics) for step in order]
        bounds, masks = world.room.copy(), None
    return SyntheticScene(
        names=[f"frame_{j:0{digits}d}.png" for j in range(num_images)],
        images=[view[0] for view in views],
        depths=[view[1] for view in views],
        c2w=path[order],
        intrinsics=intrinsics,
        bounds=bounds,
        trajectory_index=order,
        world=world,
        masks=masks,
    )


def _require_empty_folder(path: Path | str) -> Path:
    path = Path(path)
    if path.exists() and (not path.is_dir() or any(path.iterdir())):
        raise Ace0Error(f"{path} is not an empty folder; choose a new or empty folder for the synthetic scene")
    return path


def write_scene_folder(scene: SyntheticScene, path: Path | str, subset: Optional[Iterable[int]] = None) -> Path:
    """Write `path/images/<name>` PNGs and `path/reference.json` (nerfstudio style) -> `path`.

    subset: indices of the images to write (all by default). The reference poses are the
    nerfstudio `transform_matrix` (OpenGL axes) of the exact camera-to-world poses. A scene with
    masks also gets `path/masks/<image stem>.png` (8 bit, 255 = the object) and each frame their
    `mask_path`.
    """
    path = _require_empty_folder(path)
    indices = range(len(scene)) if subset is None else list(subset)
    (path / "images").mkdir(parents=True, exist_ok=True)
    if scene.masks is not None:
        (path / "masks").mkdir()
    intr = scene.intrinsics
    frames = []
    for i in indices:
        Image.fromarray(scene.images[i]).save(path / "images" / scene.names[i])
        frame = {
            "file_path": f"images/{scene.names[i]}",
            "transform_matrix": c2w_to_nerfstudio(scene.c2w[i]).tolist(),
            "fl_x": intr.fx,
            "fl_y": intr.fy,
            "cx": intr.cx,
            "cy": intr.cy,
            "w": intr.width,
            "h": intr.height,
        }
        if scene.masks is not None:
            frame["mask_path"] = f"masks/{Path(scene.names[i]).stem}.png"
            Image.fromarray(scene.masks[i].astype(np.uint8) * 255).save(path / frame["mask_path"])
        frames.append(frame)
    reference = {"camera_model": "PINHOLE", "reference_source": "synthetic", "frames": frames}
    (path / "reference.json").write_text(json.dumps(reference, indent=2))
    return path


@exit_on_user_error
def main(argv: Optional[list[str]] = None) -> None:
    """`python -m benchmark.synthetic OUT ...`: render a synthetic scene into a folder."""
    parser = argparse.ArgumentParser(description="Render a synthetic scene with exact poses into a folder.")
    parser.add_argument(
        "out", type=Path, help="new or empty folder to write images/, reference.json (and a turntable's masks/) into"
    )
    parser.add_argument("--num-images", type=int, default=30, help="number of views")
    parser.add_argument("--width", type=int, default=320, help="image width in pixels")
    parser.add_argument("--height", type=int, default=240, help="image height in pixels")
    parser.add_argument("--trajectory", choices=TRAJECTORIES, default="orbit", help="camera path")
    parser.add_argument("--seed", type=int, default=0, help="fixes the world and the path")
    parser.add_argument(
        "--focal", type=float, default=None, help="focal length in pixels (default: 70%% of the diagonal)"
    )
    parser.add_argument("--arc-deg", type=float, default=360.0, help="orbit or turntable arc in degrees")
    parser.add_argument("--shuffle", action="store_true", help="name the images in random order")
    args = parser.parse_args(argv)
    _require_empty_folder(args.out)
    start = time.perf_counter()
    scene = make_scene(
        args.num_images, args.width, args.height, args.trajectory, args.seed, args.focal, args.arc_deg, args.shuffle
    )
    seconds = time.perf_counter() - start
    write_scene_folder(scene, args.out)
    print(f"rendered {len(scene)} images of {args.width}x{args.height} in {seconds:.2f} s into {args.out}")


if __name__ == "__main__":
    main()
