"""Framing the scene for a projector: the camera that shows the arena (and the control surfaces beside
it) whole, as large as the window allows, in the part of the window the panel leaves free.

Pure geometry, no viser: :func:`frame_view` finds the camera's look-at point and distance (at a fixed
tilt) by Newton's method on the pinhole projection of the scene's extreme points, so that their bounding
box is centred in the free part of the window and fills it up to a margin. :func:`project` is that
projection (the one three.js uses for viser's camera: vertical field of view, image y down), which the
browser tests also use to check where things land.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

PANEL_CSS_PX = 400
"""Width the lab's panel (viser's "large" control width, with its margin) takes from the right of the
window, in CSS pixels; measured in Chromium at 1366, 1600 and 1920 px wide."""
PANEL_MIN_WINDOW = 900
"""Below this window width (CSS pixels) the panel is not taken out of the view (a phone: viser draws it
as a collapsible sheet)."""
MARGIN = 0.04
"""Free border on every side, as a share of the free part's height."""
TILT = math.radians(35.0)
"""The camera's angle from straight down: steep enough to read the arena, low enough to see the surfaces'
heights."""


@dataclass(frozen=True)
class CameraPose:
    """A camera looking at ``look_at`` from ``position``, world z up."""

    position: tuple[float, float, float]
    look_at: tuple[float, float, float]


def pose_at(look_at: np.ndarray, distance: float, tilt: float = TILT) -> CameraPose:
    """The camera ``distance`` from ``look_at``, tilted ``tilt`` from straight down, looking along +y."""
    position = look_at + distance * np.array([0.0, -math.sin(tilt), math.cos(tilt)])
    return CameraPose(tuple(float(v) for v in position), tuple(float(v) for v in look_at))  # type: ignore[arg-type]


def project(points: np.ndarray, pose: CameraPose, fov: float, width: float, height: float) -> np.ndarray:
    """Pixel (x right, y down) of each world point (n × 3) in a ``width`` × ``height`` image of vertical
    field of view ``fov`` (radians), seen by ``pose``. Points behind the camera get NaN."""
    position, look_at = np.asarray(pose.position), np.asarray(pose.look_at)
    forward = look_at - position
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, (0.0, 0.0, 1.0))
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    offset = np.asarray(points, dtype=float) - position
    depth = offset @ forward
    focal = (height / 2) / math.tan(fov / 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        x = width / 2 + focal * (offset @ right) / depth
        y = height / 2 - focal * (offset @ up) / depth
    pixels = np.stack([x, y], axis=1)
    pixels[depth <= 1e-6] = np.nan
    return pixels


def free_width(width: float, css_width: float | None) -> float:
    """The image width (pixels of ``width``) the panel leaves free, for a window ``css_width`` CSS pixels
    wide (None: not known yet; the image's own width is taken for it)."""
    css = css_width if css_width and css_width > 0 else width
    if css < PANEL_MIN_WINDOW:
        return width
    return width * max(0.3, 1.0 - PANEL_CSS_PX / css)


def frame_view(
    points: np.ndarray, fov: float, width: float, height: float, *, free: float | None = None, tilt: float = TILT
) -> CameraPose:
    """The camera (at ``tilt``) whose image of ``points`` (n × 3) is centred in the left ``free`` pixels
    of a ``width`` × ``height`` image (all of it by default) and as large as fits with :data:`MARGIN`."""
    free = width if free is None else free
    points = np.asarray(points, dtype=float)
    margin = MARGIN * height
    target = np.array([free / 2, height / 2])
    span = np.array([free - 2 * margin, height - 2 * margin])
    centre = (points.min(axis=0) + points.max(axis=0)) / 2
    radius = float(np.linalg.norm(points.max(axis=0) - points.min(axis=0))) / 2
    # Unknowns: look-at x, y on the floor and log(distance); residuals: the box's centre and its fill.
    state = np.array([centre[0], centre[1], math.log(max(radius, 0.1) / math.tan(fov / 2) * 1.5)])

    def residual(s: np.ndarray) -> np.ndarray:
        pixels = project(points, pose_at(np.array([s[0], s[1], 0.0]), math.exp(s[2]), tilt), fov, width, height)
        if not np.all(np.isfinite(pixels)):
            return np.array([0.0, 0.0, 10.0])  # too close: something is behind the camera; back off
        low, high = pixels.min(axis=0), pixels.max(axis=0)
        fill = float(np.max((high - low) / span))
        middle = (low + high) / 2
        return np.array([(middle[0] - target[0]) / span[0], (middle[1] - target[1]) / span[1], math.log(fill)])

    for _ in range(30):
        r = residual(state)
        if np.max(np.abs(r)) < 1e-4:
            break
        jacobian = np.empty((3, 3))
        for k in range(3):
            step = np.zeros(3)
            step[k] = 1e-4 * max(1.0, abs(state[k]))
            jacobian[:, k] = (residual(state + step) - r) / step[k]
        try:
            delta = np.linalg.solve(jacobian, r)
        except np.linalg.LinAlgError:
            break
        state = state - np.clip(delta, -1.0, 1.0)
    return pose_at(np.array([state[0], state[1], 0.0]), math.exp(state[2]), tilt)
