"""A bounded history of frames, written out as CSV and Parquet (one row per robot per control step)."""

from __future__ import annotations

import csv
from collections import deque
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np

from khepera_lab.frame import Frame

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
]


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
                ]

    def write_csv(self, path: str | Path) -> Path:
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp")
        with tmp.open("w", newline="") as handle:
            writer = csv.writer(handle)
            writer.writerow(COLUMNS)
            writer.writerows(self.rows())
        tmp.replace(path)
        return path

    def columns(self) -> dict[str, np.ndarray]:
        """Column arrays of the whole history."""
        rows = list(self.rows())
        return {name: np.array([row[k] for row in rows]) for k, name in enumerate(COLUMNS)}

    def write_parquet(self, path: str | Path) -> Path:
        import pyarrow as pa
        import pyarrow.parquet as pq

        path = Path(path)
        table = pa.table(self.columns()) if self.frames else pa.table({c: [] for c in COLUMNS})
        tmp = path.with_name(path.name + ".tmp")
        pq.write_table(table, tmp)
        tmp.replace(path)
        return path
