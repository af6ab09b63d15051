"""The camera (MODEL.md 3): its frame, a box's screen rectangle, an orbit."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from ..scene import Camera


@dataclass(frozen=True)
class CameraFrame:
    eye: np.ndarray
    forward: np.ndarray
    right: np.ndarray
    up: np.ndarray
    tan_x: float
    tan_y: float
    width: int
    height: int


def camera_frame(cam: Camera) -> CameraFrame:
    """MODEL.md 3: forward, right = forward x up, true up = right x forward."""
    eye = np.asarray(cam.position, dtype=np.float64)
    f = np.asarray(cam.look_at, dtype=np.float64) - eye
    f /= np.linalg.norm(f)
    r = np.cross(f, np.asarray(cam.up, dtype=np.float64))
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    ty = math.tan(math.radians(cam.fov) / 2.0)
    return CameraFrame(eye, f, r, u, ty * cam.width / cam.height, ty, cam.width, cam.height)


def screen_rect(frame: CameraFrame, lo, hi) -> tuple[int, int, int, int]:
    """Pixels (x, y, w, h) whose rays can meet the box [lo, hi]: the bounding
    rectangle of its projected corners, one pixel of margin; the whole screen
    when a corner is at or behind the eye (the camera is in or beside it)."""
    W, H = frame.width, frame.height
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                        for z in (lo[2], hi[2])], dtype=np.float64)
    rel = corners - frame.eye
    depth = rel @ frame.forward
    if np.any(depth <= 1e-9 * max(1.0, float(np.abs(rel).max()))):
        return 0, 0, W, H
    xn = (rel @ frame.right) / depth / frame.tan_x
    yn = (rel @ frame.up) / depth / frame.tan_y
    # Inverse of x_ndc = 2 (i + 0.5) / W - 1 and y_ndc = 1 - 2 (j + 0.5) / H.
    i = (xn + 1.0) * W / 2.0 - 0.5
    j = (1.0 - yn) * H / 2.0 - 0.5
    x0 = max(0, int(math.floor(i.min())) - 1)
    x1 = min(W, int(math.ceil(i.max())) + 2)
    y0 = max(0, int(math.floor(j.min())) - 1)
    y1 = min(H, int(math.ceil(j.max())) + 2)
    if x1 <= x0 or y1 <= y0:
        return 0, 0, 0, 0
    return x0, y0, x1 - x0, y1 - y0


def orbit_cameras(cam: Camera, frames: int) -> list[Camera]:
    """`frames` positions on a circle about look_at, around the up axis."""
    if frames <= 1:
        return [cam]
    c = np.asarray(cam.look_at, float)
    p = np.asarray(cam.position, float) - c
    u = np.asarray(cam.up, float) / np.linalg.norm(cam.up)
    out = []
    for f in range(frames):
        th = 2.0 * math.pi * f / frames
        # Rodrigues' rotation of p about u.
        q = p * math.cos(th) + np.cross(u, p) * math.sin(th) + u * np.dot(u, p) * (1 - math.cos(th))
        out.append(replace(cam, position=tuple(float(v) for v in c + q)))
    return out
