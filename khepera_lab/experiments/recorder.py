"""Trajectories as tables: one row per robot per control step, in CSV and Parquet.

* :class:`Recorder` keeps a bounded history of frames in memory (the lab, the tests, short runs);
* :class:`TrajectoryWriter` streams frames to disk as they come, a chunk at a time, so that a run of any
  length keeps its memory flat (``khepera-lab run``).
"""

from __future__ import annotations

import csv
from collections import deque
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import TextIO

import numpy as np

from khepera_lab.sim.frame import Frame

IR_COLUMNS = [f"ir_{k}" for k in range(8)]
COLUMNS = [
    "t",
    "robot",
    "role",
    "x",
    "y",
    "theta",
    "v_left",
    "v_right",
    *IR_COLUMNS,
    "target_x",
    "target_y",
    "d",
    "e",
    "d_s",
    "reward",
    "controller",
    "cooperative",
    "collisions",
    "link_age",
    "dropped",
    "fault",
]


def frame_rows(frame: Frame) -> Iterator[list]:
    """One list per robot of ``frame``, in :data:`COLUMNS` order."""
    for i, name in enumerate(frame.names):
        yield [
            round(frame.time, 9),
            name,
            frame.roles[i],
            *frame.poses[i].tolist(),
            *frame.wheel_speeds[i].tolist(),
            *frame.ir_raw[i].tolist(),
            *frame.target_points[i].tolist(),
            float(frame.distance_error[i]),
            float(frame.heading_error[i]),
            frame.d_s,
            float(frame.rewards[i]),
            frame.controllers[i],
            frame.cooperative,
            int(frame.collisions[i]),
            float(frame.link_age[i]),
            bool(frame.dropped[i]),
            frame.robot_faults[i] or "",
        ]


def write_csv_table(handle: TextIO, rows: Iterable[list]) -> None:
    """The :data:`COLUMNS` header and ``rows`` as CSV into an open text ``handle`` (a file opened with
    ``newline=""``, or a StringIO): the one CSV layout of :meth:`Recorder.write_csv` and the lab's download."""
    writer = csv.writer(handle)
    writer.writerow(COLUMNS)
    writer.writerows(rows)


def rows_to_columns(rows: list[list]) -> dict[str, np.ndarray]:
    """Column arrays from rows in :data:`COLUMNS` order."""
    return {name: np.array([row[k] for row in rows]) for k, name in enumerate(COLUMNS)}


class Recorder:
    """Keeps the last ``max_frames`` frames (all of them when None); the oldest are dropped first."""

    def __init__(self, max_frames: int | None = 100_000) -> None:
        self.frames: deque[Frame] = deque(maxlen=max_frames)

    def append(self, frame: Frame) -> None:
        self.frames.append(frame)

    def extend(self, frames: Iterable[Frame]) -> None:
        self.frames.extend(frames)

    def __len__(self) -> int:
        return len(self.frames)

    def rows(self) -> Iterator[list]:
        """One list per robot per frame, in :data:`COLUMNS` order."""
        for frame in self.frames:
            yield from frame_rows(frame)

    def write_csv(self, path: str | Path) -> Path:
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp")
        with tmp.open("w", newline="") as handle:
            write_csv_table(handle, self.rows())
        tmp.replace(path)
        return path

    def columns(self) -> dict[str, np.ndarray]:
        """Column arrays of the whole history."""
        return rows_to_columns(list(self.rows()))

    def write_parquet(self, path: str | Path) -> Path:
        import pyarrow as pa
        import pyarrow.parquet as pq

        path = Path(path)
        table = pa.table(self.columns()) if self.frames else pa.table({c: [] for c in COLUMNS})
        tmp = path.with_name(path.name + ".tmp")
        pq.write_table(table, tmp)
        tmp.replace(path)
        return path


class TrajectoryWriter:
    """Streams frames into a CSV and/or a Parquet file, ``chunk_frames`` at a time (flat memory).

    The files are written beside their final names and moved into place by :meth:`close`, so a run that
    fails leaves no half-written trajectory under the final name. Use as a context manager.
    """

    def __init__(
        self, csv_path: str | Path | None, parquet_path: str | Path | None, *, chunk_frames: int = 500
    ) -> None:
        self.csv_path = Path(csv_path) if csv_path is not None else None
        self.parquet_path = Path(parquet_path) if parquet_path is not None else None
        self.chunk_frames = chunk_frames
        self.frames = 0
        self._pending: list[list] = []
        self._pending_frames = 0
        self._csv_handle = None
        self._csv_writer = None
        self._parquet = None
        if self.csv_path is not None:
            self._csv_handle = self._tmp(self.csv_path).open("w", newline="")
            self._csv_writer = csv.writer(self._csv_handle)
            self._csv_writer.writerow(COLUMNS)

    @staticmethod
    def _tmp(path: Path) -> Path:
        return path.with_name(path.name + ".tmp")

    def write(self, frame: Frame) -> None:
        self._pending.extend(frame_rows(frame))
        self._pending_frames += 1
        self.frames += 1
        if self._pending_frames >= self.chunk_frames:
            self._flush()

    def _flush(self) -> None:
        if not self._pending:
            return
        if self._csv_writer is not None:
            self._csv_writer.writerows(self._pending)
        if self.parquet_path is not None:
            import pyarrow as pa
            import pyarrow.parquet as pq

            table = pa.table(rows_to_columns(self._pending))
            if self._parquet is None:
                self._parquet = pq.ParquetWriter(self._tmp(self.parquet_path), table.schema)
            self._parquet.write_table(table)
        self._pending = []
        self._pending_frames = 0

    def close(self) -> None:
        """Write what is left and move the files into place."""
        self._flush()
        if self._csv_handle is not None:
            self._csv_handle.close()
            self._csv_handle = None
            self._tmp(self.csv_path).replace(self.csv_path)  # type: ignore[arg-type]
        if self.parquet_path is not None:
            if self._parquet is None:
                import pyarrow as pa
                import pyarrow.parquet as pq

                pq.write_table(pa.table({c: [] for c in COLUMNS}), self._tmp(self.parquet_path))
            else:
                self._parquet.close()
                self._parquet = None
            self._tmp(self.parquet_path).replace(self.parquet_path)

    def abort(self) -> None:
        """Drop the half-written files (a run that failed)."""
        if self._csv_handle is not None:
            self._csv_handle.close()
            self._csv_handle = None
        if self._parquet is not None:
            self._parquet.close()
            self._parquet = None
        for path in (self.csv_path, self.parquet_path):
            if path is not None:
                self._tmp(path).unlink(missing_ok=True)

    def __enter__(self) -> TrajectoryWriter:
        return self

    def __exit__(self, kind: object, error: object, trace: object) -> None:
        if kind is None:
            self.close()
        else:
            self.abort()
