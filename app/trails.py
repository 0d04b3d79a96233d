"""Trails of the robots and their time marks, bounded so that memory and bandwidth stay flat.

Trails are chunks of line segments: the last few points live in a small "tail" node that is re-sent when
it grows; every ``chunk_points`` points the tail is frozen into its own line-segments node, every
``merge_every`` such chunks become one node, and the oldest chunks are removed. Time marks are point
clouds every few seconds, the oldest removed too.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
import viser

from khepera_lab.sim.frame import Frame

from ._viser import set_props_together
from .look import TRAIL_Z


class TrailChunks:
    """Trails of N robots as bounded chunks of line segments, oldest dropped.

    ``add(points)`` appends one point per robot. The tail (points since the last chunk) is re-sent each
    time; a full tail becomes an immutable chunk node of N×``chunk_points`` segments.
    """

    def __init__(
        self,
        scene: viser.SceneApi,
        colours: np.ndarray,
        *,
        prefix: str = "/trails",
        chunk_points: int = 32,
        max_chunks: int = 120,
        merge_every: int = 1,
        thickness: float = 0.006,
    ) -> None:
        self.merge_every = merge_every
        """Every this many chunks are replaced by one node holding all their segments (1: never). Small
        chunks keep the re-sent tail short; merging them keeps the nodes few (each node is a handle and a
        message kept for every browser: a lab of 40 sandboxes made thousands of them a lesson)."""
        self._unmerged = 0
        self._scene = scene
        self._colours = np.asarray(colours, dtype=np.uint8)
        self._prefix = prefix
        self.chunk_points = chunk_points
        self.max_chunks = max_chunks
        self._thickness = thickness
        self._tail: list[np.ndarray] = []
        self._tail_handle: viser.LineSegmentsHandle | None = None
        self.chunks: deque[viser.LineSegmentsHandle] = deque()
        self._next_chunk_id = 0
        self.visible = True

    def _segments(self, points: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        stacked = np.stack(points)  # K+1 × N × 2
        count = stacked.shape[1]
        starts, ends = stacked[:-1], stacked[1:]
        segments = np.zeros((count, len(points) - 1, 2, 3), dtype=np.float32)
        segments[:, :, 0, :2] = np.transpose(starts, (1, 0, 2))
        segments[:, :, 1, :2] = np.transpose(ends, (1, 0, 2))
        segments[..., 2] = TRAIL_Z
        colours = np.broadcast_to(self._colours[:, None, None, :], segments.shape).reshape(-1, 2, 3)
        return segments.reshape(-1, 2, 3), np.ascontiguousarray(colours)

    def add(self, points: np.ndarray) -> None:
        """Append one (x, y) point per robot (N×2)."""
        self._tail.append(np.asarray(points, dtype=np.float32)[:, :2].copy())
        if len(self._tail) < 2:
            return
        segments, colours = self._segments(self._tail)
        if len(self._tail) > self.chunk_points:
            handle = self._scene.add_line_segments(
                f"{self._prefix}/chunk_{self._next_chunk_id}",
                segments,
                colours,
                thickness=self._thickness,
                visible=self.visible,
            )
            self._next_chunk_id += 1
            self.chunks.append(handle)
            self._unmerged += 1
            if self.merge_every > 1 and self._unmerged >= self.merge_every:
                self._merge_newest(self._unmerged)
            bound = self.max_chunks * self.chunk_points * len(self._colours)
            while len(self.chunks) > 1 and self.segment_count_of_chunks > bound:
                self.chunks.popleft().remove()
            self._tail = [self._tail[-1]]
            if self._tail_handle is not None:
                self._tail_handle.remove()
                self._tail_handle = None
            return
        if self._tail_handle is None:
            self._tail_handle = self._scene.add_line_segments(
                f"{self._prefix}/tail", segments, colours, thickness=self._thickness, visible=self.visible
            )
        else:
            set_props_together(self._tail_handle, points=segments, colors=colours)

    def _merge_newest(self, count: int) -> None:
        """Replace the newest ``count`` chunks by one node with all their segments, in time order per robot."""
        merged = [self.chunks.pop() for _ in range(count)][::-1]
        robots = len(self._colours)
        per_robot = [np.asarray(h.points).reshape(robots, -1, 2, 3) for h in merged]
        segments = np.concatenate(per_robot, axis=1).reshape(-1, 2, 3)
        colours = np.concatenate([np.asarray(h.colors).reshape(robots, -1, 2, 3) for h in merged], axis=1)
        handle = self._scene.add_line_segments(
            f"{self._prefix}/chunk_{self._next_chunk_id}",
            segments,
            colours.reshape(-1, 2, 3),
            thickness=self._thickness,
            visible=self.visible,
        )
        self._next_chunk_id += 1
        for old in merged:
            old.remove()
        self.chunks.append(handle)
        self._unmerged = 0

    @property
    def segment_count_of_chunks(self) -> int:
        """Segments in the chunk nodes (the tail not counted): what the trail's length bound counts."""
        return sum(int(h.points.shape[0]) for h in self.chunks)

    def set_visible(self, visible: bool) -> None:
        self.visible = visible
        for handle in self.chunks:
            handle.visible = visible
        if self._tail_handle is not None:
            self._tail_handle.visible = visible

    def clear(self) -> None:
        """Remove every chunk and the tail."""
        while self.chunks:
            self.chunks.popleft().remove()
        if self._tail_handle is not None:
            self._tail_handle.remove()
            self._tail_handle = None
        self._tail = []
        self._unmerged = 0

    @property
    def segment_count(self) -> int:
        """Segments currently in the scene (chunks and tail), for tests and the benchmark."""
        total = self.segment_count_of_chunks
        if self._tail_handle is not None:
            total += int(self._tail_handle.points.shape[0])
        return total


# ------------------------------------------------------------------------------------------- scene


class TimeMarks:
    """Robot positions every few seconds (paper Fig. 8, 14) as small point clouds, with a time label by
    the leader; the oldest are removed beyond ``max_marks``.

    Marks share a point cloud ``group`` at a time (the newest group's cloud is re-sent as it grows, a few
    hundred bytes every few seconds), so a long run keeps a few nodes, not one per mark: each node is a
    handle and a message kept for every browser."""

    def __init__(self, scene: viser.SceneApi, *, max_marks: int = 40, prefix: str = "/marks", group: int = 8) -> None:
        self._scene = scene
        self.max_marks = max_marks
        self.group = group
        self._prefix = prefix
        self.colours = np.zeros((0, 3), dtype=np.uint8)
        self.marks: deque[tuple[_MarkGroup, viser.LabelHandle | None]] = deque()
        self._groups: deque[_MarkGroup] = deque()
        self._visible = True
        self._last_label_at: tuple[float, float] | None = None

    def __len__(self) -> int:
        return len(self.marks)

    def add(self, frame: Frame, *, visible: bool = True) -> None:
        """Mark every robot's position at ``frame``."""
        self._visible = visible
        points = np.zeros((frame.robot_count, 3), dtype=np.float32)
        points[:, :2] = frame.poses[:, :2]
        points[:, 2] = TRAIL_Z + 0.001
        key = f"{frame.step}"
        newest = self._groups[-1] if self._groups else None
        if newest is None or newest.added >= self.group or newest.points[0].shape != points.shape:
            newest = _MarkGroup(f"{self._prefix}/points_{key}")
            self._groups.append(newest)
        newest.points.append(points)
        newest.colours.append(np.asarray(self.colours, dtype=np.uint8))
        newest.added += 1
        self._draw(newest)
        # A time label by the leader, unless it would sit on the previous one (a leader that waits).
        leader = (float(frame.poses[0, 0]), float(frame.poses[0, 1]))
        label = None
        if self._last_label_at is None or math.dist(leader, self._last_label_at) > 0.12:
            self._last_label_at = leader
            label = self._scene.add_label(
                f"{self._prefix}/label_{key}",
                f"{frame.time:.0f} s",
                position=(leader[0], leader[1] + 0.1, 0.02),
                font_size_mode="scene",
                font_scene_height=0.05,
                visible=visible,
            )
        self.marks.append((newest, label))
        while len(self.marks) > self.max_marks:
            group, old_label = self.marks.popleft()
            if old_label is not None:
                old_label.remove()
            group.points.pop(0)
            group.colours.pop(0)
            if group.points:
                self._draw(group)
            else:
                if group.cloud is not None:
                    group.cloud.remove()
                self._groups.remove(group)

    def _draw(self, group: _MarkGroup) -> None:
        points, colours = np.concatenate(group.points), np.concatenate(group.colours)
        if group.cloud is None or group.cloud.points.shape != points.shape:
            if group.cloud is not None:
                group.cloud.remove()
            group.cloud = self._scene.add_point_cloud(
                group.name, points, colors=colours, point_size=0.03, point_shape="circle", visible=self._visible
            )
        else:
            set_props_together(group.cloud, points=points, colors=colours)

    def set_visible(self, visible: bool) -> None:
        self._visible = visible
        for group in self._groups:
            if group.cloud is not None:
                group.cloud.visible = visible
        for _, label in self.marks:
            if label is not None:
                label.visible = visible

    def clear(self) -> None:
        while self.marks:
            _, label = self.marks.popleft()
            if label is not None:
                label.remove()
        while self._groups:
            group = self._groups.popleft()
            if group.cloud is not None:
                group.cloud.remove()
        self._last_label_at = None


class _MarkGroup:
    """The point cloud of a few consecutive time marks (each mark: one point per robot)."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.cloud: viser.PointCloudHandle | None = None
        self.points: list[np.ndarray] = []
        self.colours: list[np.ndarray] = []
        self.added = 0
