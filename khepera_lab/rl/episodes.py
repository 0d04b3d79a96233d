"""The one episode sampler both environments draw from: random starts, targets, obstacles and bystanders.

An :class:`EpisodeSampler` is built from an environment's settings (:class:`~khepera_lab.rl.config.EnvConfig`)
and draws each episode from the environment's random generator, in a fixed order (so an episode is a
function of the seed alone):

1. the start: the (lead) robot uniform in the arena shrunk by ``margin``, its heading uniform; the target
   at a distance uniform in ``target_distance``, at a uniform bearing, inside the same margin; in a
   formation, each follower at its slot plus an offset of length up to ``follower_offset`` and a uniform
   heading; redrawn until everyone is inside the margin and no two robots are closer than
   ``min_separation``;
2. in a share ``obstacle_probability`` of the episodes, 1 to ``max_obstacles`` obstacles: for a lone
   robot (:meth:`EpisodeSampler.path_obstacles`), cylinders near its straight path and robot-sized
   bystanders beside its start or its target (the neighbours a follower meets); for a formation, the
   evaluation layouts' obstacles across the followers' lanes
   (:func:`khepera_lab.experiments.layouts.place_obstacles`);
3. the simulation's seed;
4. for a lone robot, the target's motion: in a share ``moving_probability`` of the episodes a constant
   velocity of up to ``target_speed`` in a uniform direction (0: it stands still);
5. for a formation with ``follower_fault_probability`` > 0, in that share of the episodes one follower's
   failure (:meth:`EpisodeSampler.follower_fault`). Nothing is drawn for it at 0, so the episodes
   of a config without faults are those drawn before the setting existed.

:func:`episode_scenario` turns an episode into the :class:`~khepera_lab.model.scenario.Scenario` the
environment runs.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from khepera_lab.experiments.layouts import place_obstacles
from khepera_lab.model.scenario import (
    BraitenbergConfig,
    CylinderObstacle,
    FaultsConfig,
    FormationConfig,
    RobotConfig,
    RobotFault,
    Scenario,
    Slot,
    Target,
)
from khepera_lab.rl.config import EnvConfig, FormationEnvConfig, GoToTargetConfig
from khepera_lab.sim.formation import shape_slots, slot_position

Pose = tuple[float, float, float]
OPEN_ENDED_DURATION = 3600.0
"""The scenario duration (s) of an environment that does not truncate its episodes itself (a nominal
figure: an environment steps its simulation one period at a time, whatever the duration)."""
BYSTANDER_REACH = (0.22, 0.35)
"""How far from a lone robot's start or target a robot-sized bystander stands (m, centre to point)."""


@dataclass(frozen=True)
class Episode:
    """One episode's random draw."""

    poses: tuple[Pose, ...]
    """Robot 0 (the learner, or the leader) first, then the followers."""
    target: tuple[float, float]
    obstacles: tuple[CylinderObstacle | dict, ...]
    seed: int
    """The simulation's seed (its IR noise, faults)."""
    target_velocity: tuple[float, float] = (0.0, 0.0)
    """m/s; a lone robot's target may move (:attr:`GoToTargetConfig.target_speed`)."""
    faults: tuple[RobotFault, ...] = ()
    """A formation's follower failures (:attr:`FormationEnvConfig.follower_fault_probability`)."""


class EpisodeSampler:
    """Random episodes for an environment's settings (see the module docstring for what is drawn)."""

    def __init__(self, config: GoToTargetConfig | FormationEnvConfig) -> None:
        self.config = config
        self.slots: tuple[Slot, ...] = ()
        if isinstance(config, FormationEnvConfig):
            formation = config.formation
            if formation.slots is not None:
                self.slots = tuple(formation.slots)
            else:
                assert formation.shape is not None
                self.slots = tuple(shape_slots(formation.shape, formation.spacing, config.followers))

    def sample(self, rng: np.random.Generator) -> Episode:
        """The next episode, drawn from ``rng``."""
        poses, target = self.start(rng)
        obstacles: Sequence[CylinderObstacle | dict] = ()
        if self.config.obstacle_probability > 0 and rng.uniform() < self.config.obstacle_probability:
            if self.slots:
                obstacles = self.lane_obstacles(rng, poses, target)
            else:
                obstacles = self.path_obstacles(rng, poses[0], target)
        seed = int(rng.integers(2**31))
        velocity = self.target_motion(rng) if isinstance(self.config, GoToTargetConfig) else (0.0, 0.0)
        faults: tuple[RobotFault, ...] = ()
        faulty = isinstance(self.config, FormationEnvConfig) and self.config.follower_fault_probability > 0
        if faulty and rng.uniform() < self.config.follower_fault_probability:
            faults = (self.follower_fault(rng),)
        return Episode(tuple(poses), target, tuple(obstacles), seed, velocity, faults)

    def follower_fault(self, rng: np.random.Generator) -> RobotFault:
        """One follower's failure at a uniform time in the first half of the episode: its motors stop,
        one wheel keeps 0-40 % of its speed (a lagging follower), or it is kidnapped to a uniform pose
        inside the margin; which follower and which failure are uniform."""
        config = self.config
        assert isinstance(config, FormationEnvConfig)
        follower = int(rng.integers(1, len(self.slots) + 1))
        steps = config.max_episode_steps or 600
        at = float(rng.uniform(0.0, 0.5 * steps * config.control_period))
        kind = ("stop", "wheel", "kidnap")[int(rng.integers(3))]
        name = f"follower_{follower}"
        if kind == "wheel":
            side = "left" if rng.uniform() < 0.5 else "right"
            return RobotFault(robot=name, kind="wheel", at=at, wheel=side, factor=float(rng.uniform(0.0, 0.4)))
        if kind == "kidnap":
            half_w = config.arena.width / 2 - config.margin
            half_h = config.arena.height / 2 - config.margin
            return RobotFault(
                robot=name, kind="kidnap", at=at, x=float(rng.uniform(-half_w, half_w)),
                y=float(rng.uniform(-half_h, half_h)), theta=float(rng.uniform(-math.pi, math.pi)),
            )
        return RobotFault(robot=name, kind="stop", at=at)

    def start(self, rng: np.random.Generator) -> tuple[list[Pose], tuple[float, float]]:
        """The robots' start poses (the lead robot first) and the target."""
        config = self.config
        half_w = config.arena.width / 2 - config.margin
        half_h = config.arena.height / 2 - config.margin
        offset = config.follower_offset if isinstance(config, FormationEnvConfig) else 0.0
        separation = config.min_separation if isinstance(config, FormationEnvConfig) else 0.0
        while True:
            x, y, theta = (
                rng.uniform(-half_w, half_w),
                rng.uniform(-half_h, half_h),
                rng.uniform(-math.pi, math.pi),
            )
            distance, bearing = rng.uniform(*config.target_distance), rng.uniform(-math.pi, math.pi)
            target = (x + distance * math.cos(bearing), y + distance * math.sin(bearing))
            poses = [(x, y, theta)]
            for slot in self.slots:
                sx, sy = slot_position(x, y, theta, slot)
                radius, angle = offset * math.sqrt(rng.uniform()), rng.uniform(-math.pi, math.pi)
                heading = rng.uniform(-math.pi, math.pi)
                poses.append((sx + radius * math.cos(angle), sy + radius * math.sin(angle), heading))
            inside = all(abs(px) <= half_w and abs(py) <= half_h for px, py, _ in poses)
            inside = inside and abs(target[0]) <= half_w and abs(target[1]) <= half_h
            apart = all(
                math.dist(a[:2], b[:2]) >= separation for k, a in enumerate(poses) for b in poses[k + 1 :]
            )
            if inside and apart:
                return [(float(a), float(b), float(c)) for a, b, c in poses], (float(target[0]), float(target[1]))

    def path_obstacles(
        self, rng: np.random.Generator, start: Pose, goal: tuple[float, float]
    ) -> list[CylinderObstacle]:
        """A lone robot's 1..max_obstacles cylinders: the first near the straight path, the others near
        the path or, robot-sized, beside the start or the goal; all clear of both and of each other."""
        config = self.config
        body = config.robot.body_radius
        half_w = config.arena.width / 2 - 0.15
        half_h = config.arena.height / 2 - 0.15
        origin = start[:2]
        placed: list[CylinderObstacle] = []
        for k in range(int(rng.integers(1, config.max_obstacles + 1))):
            for _ in range(50):
                if k == 0 or rng.uniform() < 0.5:
                    t = rng.uniform(0.2, 0.8)
                    x = origin[0] + t * (goal[0] - origin[0]) + rng.normal(0.0, 0.08)
                    y = origin[1] + t * (goal[1] - origin[1]) + rng.normal(0.0, 0.08)
                    radius = rng.uniform(0.03, 0.12)
                else:
                    cx, cy = goal if rng.uniform() < 0.5 else origin
                    angle, reach = rng.uniform(-math.pi, math.pi), rng.uniform(*BYSTANDER_REACH)
                    x, y = cx + reach * math.cos(angle), cy + reach * math.sin(angle)
                    radius = body
                if abs(x) > half_w or abs(y) > half_h:
                    continue
                if math.dist((x, y), origin) < radius + body + 0.02 or math.dist((x, y), goal) < radius + 0.1:
                    continue
                if any(math.dist((x, y), (o.x, o.y)) < radius + o.radius + 0.2 for o in placed):
                    continue
                placed.append(CylinderObstacle(name=f"obstacle_{k}", x=float(x), y=float(y), radius=float(radius)))
                break
        return placed

    def lane_obstacles(
        self, rng: np.random.Generator, poses: Sequence[Pose], target: tuple[float, float]
    ) -> list[dict]:
        """A formation's obstacles, as the evaluation layouts place them (every other one across a
        follower's lane to its final slot), clear of every start, the target and the final slots; none
        if 20 tries do not fit."""
        heading = math.atan2(target[1] - poses[0][1], target[0] - poses[0][0])
        finals = [slot_position(target[0], target[1], heading, slot) for slot in self.slots]
        half_w, half_h = self.config.arena.width / 2, self.config.arena.height / 2
        for _ in range(20):
            count = int(rng.integers(1, self.config.max_obstacles + 1))
            placed = place_obstacles(rng, count, poses, target, finals, half_w, half_h)
            if placed is not None:
                return placed
        return []

    def target_motion(self, rng: np.random.Generator) -> tuple[float, float]:
        """A lone robot's target velocity (m/s): moving in a share ``moving_probability`` of the
        episodes, at up to ``target_speed`` in a uniform direction."""
        assert isinstance(self.config, GoToTargetConfig)
        moving = rng.uniform() < self.config.moving_probability
        if self.config.target_speed > 0 and moving:
            heading = rng.uniform(-math.pi, math.pi)
            speed = rng.uniform(0.0, self.config.target_speed)
            return (speed * math.cos(heading), speed * math.sin(heading))
        return (0.0, 0.0)


def episode_scenario(
    config: EnvConfig,
    episode: Episode,
    name: str,
    robots: Sequence[RobotConfig],
    formation: FormationConfig | None = None,
) -> Scenario:
    """The scenario an environment runs for ``episode``: its robots (placed at the episode's poses by
    the caller), target, obstacles and seed, with the settings' arena, robot model, avoidance layer,
    reward weights and timing."""
    steps = config.max_episode_steps
    return Scenario(
        name=name,
        arena=config.arena,
        robot=config.robot,
        robots=list(robots),
        formation=formation or FormationConfig(),
        target=Target(x=episode.target[0], y=episode.target[1]),
        obstacles=list(episode.obstacles),
        avoidance=BraitenbergConfig(enabled=config.avoidance),
        rewards=config.rewards,
        control_period=config.control_period,
        substeps=config.substeps,
        duration=steps * config.control_period if steps is not None else OPEN_ENDED_DURATION,
        seed=episode.seed,
        faults=FaultsConfig(robot_faults=episode.faults),
    )
