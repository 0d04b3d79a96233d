"""IR sensors against the Webots calibration table, geometry, noise; and the position sensor."""

from __future__ import annotations

import csv
import itertools
import math

import numpy as np
import pytest

from khepera_lab.model.robot import KheperaIV
from khepera_lab.model.scenario import Arena, BoxObstacle, CylinderObstacle
from khepera_lab.sim.sensors import IRNoise, IRResponse, PositionSensor
from khepera_lab.sim.world import World

from .helpers import DATA

FRONT = 3


def _calibration() -> list[tuple[float, float]]:
    with (DATA / "ir_response_webots.csv").open() as handle:
        return [(float(r["distance_m"]), float(r["reading"])) for r in csv.DictReader(handle)]


def _front_reading(distance: float) -> tuple[float, float]:
    """(sensed distance, raw reading) of the front sensor facing a wall ``distance`` from its mount."""
    robot = KheperaIV()
    face = robot.ir_mount_radius + distance
    wall = BoxObstacle(name="wall", x=face + 0.05, y=0.0, width=0.1, height=1.0)
    world = World(robot, Arena(width=3.0, height=3.0), obstacles=[wall])
    world.add_robot(0.0, 0.0, 0.0)
    sensed = world.ir_distances()[0]
    raw = IRResponse().raw(sensed)
    return float(sensed[FRONT]), float(raw[FRONT])


@pytest.mark.parametrize("distance, reading", [row for row in _calibration() if row[0] > 0.0])
def test_front_sensor_follows_the_webots_calibration_within_5_percent(
    distance: float, reading: float
) -> None:
    sensed, raw = _front_reading(distance)
    assert sensed == pytest.approx(distance, abs=1e-6)
    assert abs(raw - reading) <= 0.05 * reading


def test_readings_between_table_points_interpolate_and_fall_with_distance() -> None:
    distances = np.linspace(0.005, 0.2, 40)
    raws = [_front_reading(float(d))[1] for d in distances]
    assert all(a >= b for a, b in itertools.pairwise(raws))
    table = _calibration()
    expected = np.interp(distances, [d for d, _ in table], [r for _, r in table])
    assert np.all(np.abs(np.array(raws) - expected) <= 0.05 * expected)


def test_nothing_in_range_reads_the_background_level_on_every_sensor() -> None:
    world = World(KheperaIV(), Arena(width=3.0, height=3.0))
    world.add_robot(0.0, 0.0, 0.0)
    sensed = world.ir_distances()[0]
    assert np.all(sensed == KheperaIV().ir_range)
    assert np.all(IRResponse().raw(sensed) == 120.0)


def test_each_sensor_looks_at_its_own_angle_and_skips_its_own_body() -> None:
    robot = KheperaIV()
    for k, angle in enumerate(robot.ir_angles_rad):
        distance = 0.1
        reach = robot.ir_mount_radius + distance + 0.05
        post = CylinderObstacle(
            name="post", x=reach * math.cos(angle), y=reach * math.sin(angle), radius=0.05
        )
        world = World(robot, Arena(width=3.0, height=3.0), obstacles=[post])
        world.add_robot(0.0, 0.0, 0.0)
        sensed = world.ir_distances()[0]
        assert sensed[k] == pytest.approx(distance, abs=1e-6), f"sensor {k}"
        others = [sensed[j] for j in range(8) if abs(j - k) > 1 and abs(j - k) != 7]
        assert all(d == robot.ir_range for d in others), f"sensor {k} leaks to non-neighbours"


def test_fast_rays_equal_pymunks_public_segment_queries() -> None:
    rng = np.random.default_rng(3)
    obstacles = [
        CylinderObstacle(name=f"c{i}", x=float(x), y=float(y), radius=0.06)
        for i, (x, y) in enumerate(rng.uniform(-0.8, 0.8, size=(12, 2)))
    ]
    world = World(KheperaIV(), Arena(width=2.0, height=2.0), obstacles=obstacles)
    for x, y, theta in rng.uniform([-0.8, -0.8, -3], [0.8, 0.8, 3], size=(20, 3)):
        world.add_robot(float(x), float(y), float(theta))
    world.step([(0.0, 0.0)] * 20)
    fast = world.ir_distances()
    assert (fast < KheperaIV().ir_range).sum() > 10  # the comparison covers real hits
    np.testing.assert_allclose(fast, world.ir_distances_public_api(), atol=1e-12)


def test_ir_noise_is_seeded_rounded_and_clipped() -> None:
    raw = np.full((3, 8), 1020.0)
    first = IRNoise(20.0, seed=5).apply(raw)
    again = IRNoise(20.0, seed=5).apply(raw)
    other = IRNoise(20.0, seed=6).apply(raw)
    assert np.array_equal(first, again) and not np.array_equal(first, other)
    assert first.max() <= 1023 and np.array_equal(first, np.rint(first))
    assert np.array_equal(IRNoise(0.0, seed=5).apply(raw), raw)
    with pytest.raises(ValueError, match="IR noise"):
        IRNoise(-1.0, seed=0)


def test_inverse_response_recovers_distance_from_a_reading() -> None:
    response = IRResponse()
    distances = np.linspace(0.0, 0.2, 21)
    np.testing.assert_allclose(response.distance_from_raw(response.raw(distances)), distances, atol=1e-9)


def test_position_sensor_is_exact_by_default_and_noisy_when_asked() -> None:
    poses = np.array([[0.1, 0.2, 0.3], [1.0, -1.0, 2.0]])
    assert PositionSensor().measure(poses) is poses
    noisy = PositionSensor(position_std=0.01, heading_std=0.05, seed=1).measure(poses)
    assert not np.allclose(noisy, poses)
    assert np.abs(noisy - poses).max() < 0.5
