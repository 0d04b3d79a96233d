"""Random formation layouts: what the evaluation suite runs, and what the formation environment trains on.

A layout draws, from a random generator alone:

* an arena of 3.5-5 × 3-4 m; a wedge, line or column of 2-4 followers, 0.4-0.6 m apart;
* the leader anywhere, heading anywhere, and its goal 1-2.5 m away at any bearing;
* each follower near or far from its slot (0-0.9 m off) with any heading;
* 0-4 obstacles (cylinders and turned boxes), some across a follower's lane (the straight path from its
  start to its slot at the goal), some anywhere; in some layouts the goal is put so that a final slot
  lies near a wall.

It rejects what no controller could do: robots overlapping at the start, obstacles on a start, on the
goal or on a final slot, slots at the goal outside the arena for any final heading within ±0.5 rad of the
straight bearing, gaps narrower than a robot can pass (:data:`PASSAGE` between obstacles and from walls).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from khepera_lab.model.scenario import FaultsConfig, Scenario, Slot
from khepera_lab.sim.formation import shape_slots, slot_position

SHAPES = ("wedge", "line", "column")
VILLELA_SPEED = 0.05
ROBOT_CLEARANCE = 0.25
"""Closest start-to-start distance of two robots (centres, m)."""
PASSAGE = 0.3
"""Narrowest gap left between two obstacles, or an obstacle and a wall (m)."""
BODY = 0.0704
REVERSAL_HOLD = 0.25
"""The suite's wheel-reversal hysteresis (s): 5 control periods (README, "Chatter")."""
SLOT_TOLERANCE = 0.05
"""The suite's ``formation.slot_tolerance`` (m): a follower this close to its slot is where the suite
counts a robot as arrived (``evaluation.STALL_DISTANCE``), so its cooperative leader does not wait for
the rest of it."""
FORMATION_FRAME = "route"
"""The suite's ``formation.frame``: the slots face the route from the leader's start to its goal, the
heading the layouts' final slots are checked at (inside the arena, off every obstacle); in the leader's
frame (the paper's) they swing round with every turn of the leader, and the final ones can land in a
wall or an obstacle (README, "The formation's frame")."""
PASS_CLEARANCE = 0.25
"""The suite's ``formation.pass_clearance`` (m): a follower whose leader is in the way to its slot goes
round the leader's back, this far from its centre (a 0.11 m gap between the bodies), instead of driving
alongside it (README, "Giving way")."""


@dataclass(frozen=True)
class SuiteConfig:
    """Which layouts and how many: everything else follows from the seed."""

    seed: int = 2025
    layouts: int = 50
    max_obstacles: int = 4
    max_followers: int = 4
    faults: FaultsConfig | None = None
    """Sensor and radio faults for every layout (None: none)."""
    fallback: bool = True
    """Run the liveness fallback (``FallbackConfig``) in every layout: the suite measures the lab as it
    is deployed. Training validations turn it off, so a policy is chosen on its own behaviour."""
    pass_by: bool = True
    """With the fallback, its pass-by (``FallbackConfig.pass_by``): a robot the fallback's law turns into
    an obstacle is driven round it instead of pivoting."""
    drift: bool = True
    """With the fallback, its drift test (``FallbackConfig.drift``): a robot that drives away from its
    target is handed to the fallback's law too."""
    reversal_hold: float = REVERSAL_HOLD
    """The wheel-reversal hysteresis of every layout (``SmoothingConfig.reversal_hold``, s; 0: off), as
    deployed; training validations turn it off too."""
    slot_tolerance: float = SLOT_TOLERANCE
    """Every layout's ``formation.slot_tolerance`` (m; 0: eq. 7's d_s exactly). Training validations
    keep 0, as the recipe was trained and chosen with."""
    formation_frame: str = FORMATION_FRAME
    """Every layout's ``formation.frame`` (``route`` or ``leader``). Training validations keep
    ``leader``, as the recipe was trained and chosen with."""
    pass_clearance: float = PASS_CLEARANCE
    """Every layout's ``formation.pass_clearance`` (m; 0: followers steer straight at their slots).
    Training validations keep 0, as the recipe was trained and chosen with."""


def _inside(x: float, y: float, half_w: float, half_h: float, margin: float) -> bool:
    return abs(x) <= half_w - margin and abs(y) <= half_h - margin


def _final_slots(
    goal: tuple[float, float], heading: float, slots: Sequence[Slot]
) -> list[tuple[float, float]]:
    return [slot_position(goal[0], goal[1], heading, slot) for slot in slots]


def _obstacle(rng: np.random.Generator, name: str, x: float, y: float) -> tuple[dict, float]:
    """An obstacle description at (x, y) and the radius of the circle that holds it."""
    if rng.uniform() < 0.5:
        radius = float(rng.uniform(0.04, 0.1))
        return {"kind": "cylinder", "name": name, "x": x, "y": y, "radius": radius}, radius
    width, height = float(rng.uniform(0.08, 0.25)), float(rng.uniform(0.08, 0.25))
    angle = float(rng.uniform(-math.pi, math.pi))
    return (
        {"kind": "box", "name": name, "x": x, "y": y, "width": width, "height": height, "angle": angle},
        0.5 * math.hypot(width, height),
    )


def generate_layout(seed: int, index: int, config: SuiteConfig | None = None) -> Scenario:
    """Layout ``index`` of the suite with ``seed``, as a scenario (Villela, non-cooperative by default)."""
    config = config or SuiteConfig(seed=seed)
    rng = np.random.default_rng([seed, index])
    body = BODY
    for _ in range(10_000):
        width, height = float(rng.uniform(3.5, 5.0)), float(rng.uniform(3.0, 4.0))
        half_w, half_h = width / 2, height / 2
        followers = int(rng.integers(2, config.max_followers + 1))
        shape = SHAPES[int(rng.integers(len(SHAPES)))]
        spacing = float(rng.uniform(0.4, 0.6))
        slots = shape_slots(shape, spacing, followers)
        lx, ly = (
            float(rng.uniform(-half_w + 0.3, half_w - 0.3)),
            float(rng.uniform(-half_h + 0.3, half_h - 0.3)),
        )
        heading = float(rng.uniform(-math.pi, math.pi))
        near_wall = rng.uniform() < 0.3
        distance, bearing = float(rng.uniform(1.0, 2.5)), float(rng.uniform(-math.pi, math.pi))
        goal = (lx + distance * math.cos(bearing), ly + distance * math.sin(bearing))
        if not _inside(*goal, half_w, half_h, 0.15):
            continue
        finals = [_final_slots(goal, bearing + turn, slots) for turn in (-0.5, 0.0, 0.5)]
        wall_gap = min(min(half_w - abs(x), half_h - abs(y)) for final in finals for x, y in final)
        if wall_gap < body + 0.1:
            continue
        if near_wall != (wall_gap < body + 0.3):
            continue  # a share of the layouts puts a final slot near a wall, the others keep clear
        poses = [(lx, ly, heading)]
        for slot in slots:
            sx, sy = slot_position(lx, ly, heading, slot)
            offset, direction = 0.9 * math.sqrt(float(rng.uniform())), float(rng.uniform(-math.pi, math.pi))
            poses.append(
                (
                    sx + offset * math.cos(direction),
                    sy + offset * math.sin(direction),
                    float(rng.uniform(-math.pi, math.pi)),
                )
            )
        if not all(_inside(x, y, half_w, half_h, body + 0.08) for x, y, _ in poses):
            continue
        if any(
            math.dist(a[:2], b[:2]) < ROBOT_CLEARANCE for k, a in enumerate(poses) for b in poses[k + 1 :]
        ):
            continue
        count = int(rng.integers(0, config.max_obstacles + 1))
        obstacles = place_obstacles(rng, count, poses, goal, finals[1], half_w, half_h)
        if obstacles is None:
            continue
        robots = [{"name": "leader", "role": "leader", "x": lx, "y": ly, "theta": heading}]
        robots += [
            {"name": f"follower_{k}", "role": "follower", "x": x, "y": y, "theta": theta}
            for k, (x, y, theta) in enumerate(poses[1:], start=1)
        ]
        duration = round(60.0 + 3.0 * distance / VILLELA_SPEED)
        return Scenario.model_validate(
            {
                "name": f"layout_{seed}_{index}",
                "description": f"evaluation layout {index} of seed {seed}: {followers} followers, {shape}, "
                f"{len(obstacles)} obstacles, goal {distance:.2f} m away",
                "arena": {"width": width, "height": height},
                "robots": robots,
                "formation": {
                    "shape": shape, "spacing": spacing, "cooperative": False, "slot_tolerance": config.slot_tolerance,
                    "frame": config.formation_frame, "pass_clearance": config.pass_clearance,
                },
                "target": {"x": goal[0], "y": goal[1]},
                "obstacles": obstacles,
                "controllers": {
                    "leader": {"type": "villela", "k_f": 2.0},
                    "follower": {"type": "villela", "stop_radius": 0.005},
                },
                "duration": float(duration),
                "safety": {"enabled": True},
                "fallback": {
                    "enabled": config.fallback, "pass_by": config.pass_by, **({} if config.drift else {"drift": 0.0})
                },
                "smoothing": {"reversal_hold": config.reversal_hold},
                "seed": int(rng.integers(2**31)),
                **({"faults": config.faults.model_dump()} if config.faults is not None else {}),
            }
        )
    raise RuntimeError(f"no valid layout found for seed {seed}, index {index}")


def place_obstacles(
    rng: np.random.Generator,
    count: int,
    poses: Sequence[tuple[float, float, float]],
    goal: tuple[float, float],
    final_slots: Sequence[tuple[float, float]],
    half_w: float,
    half_h: float,
) -> list[dict] | None:
    """``count`` obstacles, every other one across a follower's lane; None if they do not fit."""
    placed: list[tuple[dict, float]] = []
    keep_off = [(x, y) for x, y, _ in poses] + [goal, *final_slots]
    for k in range(count):
        for _ in range(200):
            if k % 2 == 0:  # across a follower's lane
                follower = int(rng.integers(1, len(poses)))
                start, end = poses[follower][:2], final_slots[follower - 1]
                t = float(rng.uniform(0.3, 0.7))
                x = start[0] + t * (end[0] - start[0]) + float(rng.normal(0.0, 0.03))
                y = start[1] + t * (end[1] - start[1]) + float(rng.normal(0.0, 0.03))
            else:
                x, y = float(rng.uniform(-half_w, half_w)), float(rng.uniform(-half_h, half_h))
            spec, radius = _obstacle(rng, f"obstacle_{k + 1}", x, y)
            if not _inside(x, y, half_w, half_h, radius + PASSAGE):
                continue
            if any(math.dist((x, y), p) < radius + BODY + 0.12 for p in keep_off):
                continue
            if any(math.dist((x, y), (o["x"], o["y"])) < radius + r + PASSAGE for o, r in placed):
                continue
            placed.append((spec, radius))
            break
        else:
            return None
    return [spec for spec, _ in placed]
