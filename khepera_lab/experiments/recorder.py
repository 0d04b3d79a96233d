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


NUMERIC_COLUMNS = (
    "t", "x", "y", "theta", "v_left", "v_right", *IR_COLUMNS, "target_x", "target_y", "d", "e", "d_s",
    "reward", "cooperative", "collisions", "link_age", "dropped",
)
"""The columns a :class:`CompactRecorder` keeps as numbers (the rest are names, kept as codes)."""
_TEXT_COLUMNS = ("robot", "role", "controller", "fault")
_WHOLE = {"collisions": int, "cooperative": bool, "dropped": bool}
"""Numeric columns that are read back as another type (rows equal :func:`frame_rows`'s)."""


class CompactRecorder:
    """The rows of the last ``max_frames`` frames in blocks of numbers, not the frames themselves.

    A frame is a few kilobytes of small objects; a row here is 28 numbers and four name codes. A lab with
    40 sandboxes kept about 7 MB a sandbox in frames after two minutes, and when the sandboxes closed those
    frames, freed between the class world's, left the heap in pieces the system never got back. Blocks of
    ``block_rows`` rows are large single allocations, freed whole. :meth:`rows` gives exactly what
    :func:`frame_rows` gives for the same frames (a test).
    """

    def __init__(self, max_frames: int | None = 100_000, *, block_rows: int = 4096) -> None:
        self.max_frames = max_frames
        self.block_rows = block_rows
        self._numbers: deque[np.ndarray] = deque()
        self._codes: deque[np.ndarray] = deque()
        self._frame_of: deque[np.ndarray] = deque()
        self._used = 0
        """Rows used in the last block."""
        self._names: list[str] = []
        self._code_of: dict[str, int] = {}
        self.frames = 0
        """Frames appended since the last :meth:`clear`."""

    def __len__(self) -> int:
        """Frames kept."""
        return self.frames if self.max_frames is None else min(self.frames, self.max_frames)

    def clear(self) -> None:
        self._numbers.clear()
        self._codes.clear()
        self._frame_of.clear()
        self._used = 0
        self._names.clear()
        self._code_of.clear()
        self.frames = 0

    def _code(self, text: str) -> int:
        code = self._code_of.get(text)
        if code is None:
            code = self._code_of[text] = len(self._names)
            self._names.append(text)
        return code

    def append(self, frame: Frame) -> None:
        n = frame.robot_count
        numbers = np.empty((n, len(NUMERIC_COLUMNS)))
        numbers[:, 0] = round(frame.time, 9)
        numbers[:, 1:4] = frame.poses
        numbers[:, 4:6] = frame.wheel_speeds
        numbers[:, 6:14] = frame.ir_raw
        numbers[:, 14:16] = frame.target_points
        numbers[:, 16] = frame.distance_error
        numbers[:, 17] = frame.heading_error
        numbers[:, 18] = frame.d_s
        numbers[:, 19] = frame.rewards
        numbers[:, 20] = frame.cooperative
        numbers[:, 21] = frame.collisions
        numbers[:, 22] = frame.link_age
        numbers[:, 23] = frame.dropped
        codes = [
            (self._code(frame.names[i]), self._code(frame.roles[i]), self._code(frame.controllers[i]),
             self._code(frame.robot_faults[i] or ""))
            for i in range(n)
        ]
        start = 0
        while start < n:
            if not self._numbers or self._used == self.block_rows:
                self._numbers.append(np.empty((self.block_rows, len(NUMERIC_COLUMNS))))
                self._codes.append(np.empty((self.block_rows, len(_TEXT_COLUMNS)), dtype=np.int32))
                self._frame_of.append(np.empty(self.block_rows, dtype=np.int64))
                self._used = 0
            take = min(n - start, self.block_rows - self._used)
            rows = slice(self._used, self._used + take)
            self._numbers[-1][rows] = numbers[start : start + take]
            self._codes[-1][rows] = codes[start : start + take]
            self._frame_of[-1][rows] = self.frames
            self._used += take
            start += take
        self.frames += 1
        self._drop_old()

    def _drop_old(self) -> None:
        """Free the blocks that hold only frames older than the last ``max_frames``."""
        if self.max_frames is None:
            return
        first = self.frames - self.max_frames
        while len(self._frame_of) > 1 and self._frame_of[0][-1] < first:
            self._numbers.popleft()
            self._codes.popleft()
            self._frame_of.popleft()

    def rows(self) -> Iterator[list]:
        """One list per robot per kept frame, in :data:`COLUMNS` order, as :func:`frame_rows` gives."""
        first = 0 if self.max_frames is None else self.frames - self.max_frames
        names = self._names
        last = len(self._numbers) - 1
        index = {name: k for k, name in enumerate(NUMERIC_COLUMNS)}
        whole = {index[name]: kind for name, kind in _WHOLE.items()}
        blocks = zip(self._numbers, self._codes, self._frame_of, strict=True)
        for b, (numbers, codes, frame_of) in enumerate(blocks):
            used = self._used if b == last else self.block_rows
            kept = zip(numbers[:used].tolist(), codes[:used].tolist(), frame_of[:used].tolist(), strict=True)
            for values, code, frame in kept:
                if frame < first:
                    continue
                for k, kind in whole.items():
                    values[k] = kind(values[k])
                robot, role, controller, fault = (names[c] for c in code)
                yield [values[0], robot, role, *values[1:20], controller, *values[20:], fault]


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
