"""How the lab draws a Khepera IV and the world: colours, Khepera meshes, headings as quaternions.

Pure geometry and palette (trimesh and numpy), no viser: the scene, the plots and the trails share it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import trimesh

from khepera_lab.model.robot import KheperaIV

LEADER_COLOUR = (230, 120, 20)
FOLLOWER_COLOURS = (
    (40, 110, 220),
    (30, 160, 80),
    (150, 60, 200),
    (0, 160, 170),
    (200, 50, 120),
    (120, 120, 30),
)
FAULT_COLOUR = (120, 120, 120)
MARK_COLOUR = (25, 25, 25)
"""Wheels and heading arrows."""
TARGET_COLOUR = (220, 30, 30)
OBSTACLE_COLOUR = (140, 100, 70)
LINK_COLOUR = (0, 190, 255)
"""A fresh radio link, leader to follower; it fades to LINK_STALE_COLOUR as its last message ages."""
LINK_STALE_COLOUR = (205, 205, 205)
LINK_DROPPED_COLOUR = (60, 60, 60)
LINK_Z = 0.012
OBSTACLE_HEIGHT = 0.1
WALL_HEIGHT = 0.08
TRAIL_Z = 0.002


def robot_colour(index: int, role: str) -> tuple[int, int, int]:
    """The colour of robot ``index``: orange for the leader, a cycling palette for followers."""
    if role == "leader":
        return LEADER_COLOUR
    return FOLLOWER_COLOURS[(index - 1) % len(FOLLOWER_COLOURS)]


def link_colours(ages: np.ndarray, dropped: np.ndarray, fade_seconds: float) -> np.ndarray:
    """The colour (k×3 uint8) of each radio link: LINK_COLOUR when just heard, fading linearly to
    LINK_STALE_COLOUR over ``fade_seconds`` of silence, LINK_DROPPED_COLOUR once out of d_s. Quantised to
    tenths of the fade, so a link that ages slowly is not redrawn every frame."""
    share = np.clip(np.asarray(ages, dtype=float) / max(fade_seconds, 1e-6), 0.0, 1.0)
    share = np.round(share * 10.0) / 10.0
    fresh, stale = np.array(LINK_COLOUR, dtype=float), np.array(LINK_STALE_COLOUR, dtype=float)
    colours = fresh[None, :] * (1.0 - share[:, None]) + stale[None, :] * share[:, None]
    colours[np.asarray(dropped, dtype=bool)] = LINK_DROPPED_COLOUR
    return np.round(colours).astype(np.uint8)


def yaw_quaternions(theta: np.ndarray) -> np.ndarray:
    """wxyz quaternions (N×4) of rotations by ``theta`` about +z."""
    half = np.asarray(theta, dtype=np.float64) / 2.0
    quats = np.zeros((half.shape[0], 4))
    quats[:, 0] = np.cos(half)
    quats[:, 3] = np.sin(half)
    return quats


def yaw_from_quaternion(wxyz: np.ndarray) -> float:
    """The rotation about +z of a wxyz quaternion (its tilt, if any, is ignored)."""
    w, x, y, z = (float(v) for v in wxyz)
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


# --------------------------------------------------------------------------------- robot meshes
@dataclass(frozen=True)
class RobotMeshes:
    """The three parts of a Khepera IV look-alike, in the robot's frame (x forward, z up)."""

    body: trimesh.Trimesh
    wheels: trimesh.Trimesh
    heading: trimesh.Trimesh

    @property
    def marks(self) -> trimesh.Trimesh:
        """Wheels and heading arrow as one mesh (one colour, one batched node, half the messages)."""
        return trimesh.util.concatenate([self.wheels, self.heading])


def khepera_meshes(robot: KheperaIV) -> RobotMeshes:
    """Build the robot from primitives: a round body over two wheels, with a heading arrow on top.

    The body floats a few millimetres above the floor so that the wheels show below its rim, as on the
    real robot seen from the side; the arrow points along the robot's +x (its heading).
    """
    clearance = 0.008
    body_height = robot.body_height - clearance
    body = trimesh.creation.cylinder(radius=robot.body_radius, height=body_height, sections=40)
    body.apply_translation((0.0, 0.0, clearance + body_height / 2))
    wheel_width = 0.01
    wheels = []
    for side in (-1.0, 1.0):
        wheel = trimesh.creation.cylinder(radius=robot.wheel_radius, height=wheel_width, sections=24)
        wheel.apply_transform(trimesh.transformations.rotation_matrix(math.pi / 2, (1.0, 0.0, 0.0)))
        offset = side * (robot.axle_length / 2 + wheel_width / 2)
        wheel.apply_translation((0.0, offset, robot.wheel_radius))
        wheels.append(wheel)
    r = robot.body_radius
    # A wide arrow from the centre to the rim, dark on the coloured body: the heading reads from above.
    arrow_2d = np.array([[0.98 * r, 0.0], [-0.45 * r, 0.62 * r], [-0.2 * r, 0.0], [-0.45 * r, -0.62 * r]])
    arrow_2d = arrow_2d[[0, 1, 3]]  # convex outline for the prism; the notch is drawn by a second one
    heading = convex_prism(arrow_2d, robot.body_height, robot.body_height + 0.004)
    return RobotMeshes(body=body, wheels=trimesh.util.concatenate(wheels), heading=heading)


def convex_prism(polygon: np.ndarray, z_bottom: float, z_top: float) -> trimesh.Trimesh:
    """A prism over a convex polygon given counter-clockwise (K×2), from ``z_bottom`` to ``z_top``."""
    k = len(polygon)
    vertices = np.vstack(
        [np.column_stack([polygon, np.full(k, z_bottom)]), np.column_stack([polygon, np.full(k, z_top)])]
    )
    faces = []
    for i in range(1, k - 1):
        faces.append((0, i + 1, i))  # bottom, facing down
        faces.append((k, k + i, k + i + 1))  # top, facing up
    for i in range(k):
        j = (i + 1) % k
        faces.append((i, j, k + j))
        faces.append((i, k + j, k + i))
    return trimesh.Trimesh(vertices=vertices, faces=np.array(faces), process=False)


# ------------------------------------------------------------------------------------------ trails
