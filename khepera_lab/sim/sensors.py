"""Sensor models: the 8 IR proximity sensors' response and noise, and the position sensor.

The geometry (where each ray goes and what it hits) lives in :mod:`khepera_lab.sim.world`; this module turns
the distances the rays measure into what the robot reads, and back.
"""

from __future__ import annotations

import csv
from functools import lru_cache
from importlib import resources

import numpy as np


def _data_table(filename: str, column: str) -> tuple[np.ndarray, np.ndarray]:
    """(distance_m, ``column``) of a packaged CSV table, read-only arrays."""
    text = resources.files("khepera_lab.model.data").joinpath(filename).read_text()
    rows = list(csv.DictReader(text.splitlines()))
    distance = np.array([float(r["distance_m"]) for r in rows])
    values = np.array([float(r[column]) for r in rows])
    distance.flags.writeable = False
    values.flags.writeable = False
    return distance, values


@lru_cache(maxsize=1)
def ir_response_table() -> tuple[np.ndarray, np.ndarray]:
    """The Webots Khepera IV IR lookup table: (distance_m, reading), distance increasing.

    Source: cyberbotics/webots ``Khepera4InfraredSensor.proto`` (see ``khepera_lab/model/data/README.md``).
    """
    return _data_table("ir_response_webots.csv", "reading")


@lru_cache(maxsize=1)
def ir_noise_table() -> tuple[np.ndarray, np.ndarray]:
    """The Webots table's noise column: (distance_m, std as a fraction of the reading).

    Source: cyberbotics/webots ``Khepera4InfraredSensor.proto``, third column of the long-range
    ``lookupTable`` (see ``khepera_lab/model/data/README.md``)."""
    return _data_table("ir_noise_webots.csv", "noise_fraction")


class IRResponse:
    """Distance (m, from the sensor's mount point to the surface) to a 10-bit reading and back.

    Readings interpolate the Webots table linearly; past its last distance (0.2 m) the reading stays at
    the table's last value, the level a real sensor reads from floor reflections with nothing in front.
    """

    def __init__(self, max_reading: int = 1023) -> None:
        self.distance, self.reading = ir_response_table()
        self.max_reading = max_reading
        # np.interp wants increasing x: readings fall with distance, so invert on reversed arrays.
        self._reading_increasing = self.reading[::-1].copy()
        self._distance_for_reading = self.distance[::-1].copy()

    @property
    def background(self) -> float:
        """The reading with nothing in range."""
        return float(self.reading[-1])

    def raw(self, distance: np.ndarray) -> np.ndarray:
        """Readings (float, 0..max_reading) for sensed distances in metres."""
        return np.interp(distance, self.distance, self.reading)

    def distance_from_raw(self, raw: np.ndarray) -> np.ndarray:
        """The distance a robot infers from a reading, as a calibrated robot would (inverse table)."""
        return np.interp(raw, self._reading_increasing, self._distance_for_reading)


class IRNoise:
    """Additive Gaussian noise on raw IR readings, with its own seeded generator.

    The noisy reading is rounded to the 10-bit integer the firmware reports and clipped to 0..1023.
    """

    def __init__(self, std: float, seed: int, max_reading: int = 1023) -> None:
        if std < 0:
            raise ValueError(f"IR noise std must be >= 0, got {std}")
        self.std = std
        self.max_reading = max_reading
        self._rng = np.random.default_rng(seed)

    def apply(self, raw: np.ndarray) -> np.ndarray:
        if self.std == 0:
            return raw
        noisy = raw + self._rng.normal(0.0, self.std, size=raw.shape)
        return np.clip(np.rint(noisy), 0, self.max_reading)


class PositionSensor:
    """The paper's indoor positioning system: the true pose, optionally with Gaussian noise."""

    def __init__(self, position_std: float = 0.0, heading_std: float = 0.0, seed: int = 0) -> None:
        if position_std < 0 or heading_std < 0:
            raise ValueError("position sensor noise must be >= 0")
        self.position_std = position_std
        self.heading_std = heading_std
        self._rng = np.random.default_rng(seed)

    @property
    def noisy(self) -> bool:
        return self.position_std > 0 or self.heading_std > 0

    def measure(self, poses: np.ndarray) -> np.ndarray:
        """Measured poses (N×3: x, y, theta) from true poses."""
        if not self.noisy:
            return poses
        noise = np.empty_like(poses)
        noise[:, :2] = self._rng.normal(0.0, self.position_std, size=(poses.shape[0], 2))
        noise[:, 2] = self._rng.normal(0.0, self.heading_std, size=poses.shape[0])
        return poses + noise
