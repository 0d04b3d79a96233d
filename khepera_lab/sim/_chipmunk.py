"""The few Chipmunk calls the world makes below pymunk's public API, in one place.

pymunk's typed attribute setters and its public ``segment_query_first`` build Python objects on every
call (2.6-6.4 µs a ray here against 1.1 µs straight through its cffi binding with preallocated result
structs). The world calls these helpers on its hot path instead; ``World.ir_distances_public_api`` and a
test check that both give the same readings. Nothing else in the project touches ``pymunk._chipmunk_cffi``.
"""

from __future__ import annotations

import pymunk
from pymunk._chipmunk_cffi import ffi, lib

ALL_BITS = 0xFFFFFFFF


def shape_filter(group: int) -> object:
    """A cffi ``cpShapeFilter`` value that skips shapes of ``group`` (a robot's own body)."""
    return ffi.new("cpShapeFilter *", (group, ALL_BITS, ALL_BITS))[0]


class Queries:
    """Ray and nearest-point queries on one space, with their result structs allocated once."""

    def __init__(self, space: pymunk.Space) -> None:
        self._space = space._space
        self._segment_info = ffi.new("cpSegmentQueryInfo *")
        self._point_info = ffi.new("cpPointQueryInfo *")

    def anything_within(self, x: float, y: float, radius: float, query_filter: object) -> bool:
        """Whether any shape (but the filtered ones) lies within ``radius`` of (x, y)."""
        hit = lib.cpSpacePointQueryNearest(self._space, (x, y), radius, query_filter, self._point_info)
        return hit != ffi.NULL

    def ray_fraction(
        self, start: tuple[float, float], end: tuple[float, float], query_filter: object
    ) -> float | None:
        """How far along start -> end (0..1) the first shape is hit, or None if nothing is."""
        info = self._segment_info
        if lib.cpSpaceSegmentQueryFirst(self._space, start, end, 0.0, query_filter, info) == ffi.NULL:
            return None
        return float(info.alpha)


def body_angle(body: pymunk.Body) -> float:
    return lib.cpBodyGetAngle(body._body)


def body_pose(body: pymunk.Body) -> tuple[float, float, float]:
    """(x, y, angle) of a body, the angle unwrapped as Chipmunk integrates it."""
    handle = body._body
    position = lib.cpBodyGetPosition(handle)
    return position.x, position.y, lib.cpBodyGetAngle(handle)


def set_body_velocity(body: pymunk.Body, velocity: tuple[float, float], angular_velocity: float) -> None:
    handle = body._body
    lib.cpBodySetVelocity(handle, velocity)
    lib.cpBodySetAngularVelocity(handle, angular_velocity)
