"""The simulation loop: one object owns the world and advances it one control period per ``step()``.

Per step, for every robot (paper Fig. 3-4): position sensor → errors (d, e) → position controller →
Braitenberg layer → saturation → motors. Commands queued from any thread (a web UI's callbacks) are
applied between steps, by the thread that calls ``step()``; nothing else touches the world. Each step
hands out an immutable :class:`Frame`.
"""

from __future__ import annotations

import math
import queue
from dataclasses import dataclass, field
from time import perf_counter

import numpy as np

from khepera_lab.controllers import BraitenbergLayer, Controller, Observation, make_controller
from khepera_lab.formation import formation_slots, position_errors, shape_slots, slot_position
from khepera_lab.rewards import follower_reward, leader_reward
from khepera_lab.robot import saturate_wheels, wrap_angle
from khepera_lab.scenario import (
    BoxObstacle,
    ControllerConfig,
    CylinderObstacle,
    FormationShape,
    Scenario,
    Slot,
)
from khepera_lab.sensors import IRNoise, IRResponse, PositionSensor
from khepera_lab.world import World


class CommandError(ValueError):
    """A command that cannot be applied; the message says why. The world is left unchanged."""


# ----------------------------------------------------------------------------------------- commands
@dataclass(frozen=True)
class SetTarget:
    """Move the leader's target point."""

    x: float
    y: float


@dataclass(frozen=True)
class MoveObstacle:
    name: str
    x: float
    y: float
    angle: float | None = None


@dataclass(frozen=True)
class AddObstacle:
    obstacle: BoxObstacle | CylinderObstacle


@dataclass(frozen=True)
class RemoveObstacle:
    name: str


@dataclass(frozen=True)
class SetController:
    """Swap the controller of one robot (by index or name) or of a role (``leader``/``followers``)."""

    who: int | str
    config: ControllerConfig


@dataclass(frozen=True)
class SetCooperative:
    cooperative: bool


@dataclass(frozen=True)
class SetAvoidance:
    enabled: bool


@dataclass(frozen=True)
class SetFormation:
    """A named shape with spacing, or explicit slots (then ``shape`` is ignored)."""

    shape: FormationShape | None = None
    spacing: float | None = None
    slots: tuple[Slot, ...] | None = None


@dataclass(frozen=True)
class Reset:
    """Start over from the scenario (a new one if given), seed included."""

    scenario: Scenario | None = None


Command = (
    SetTarget
    | MoveObstacle
    | AddObstacle
    | RemoveObstacle
    | SetController
    | SetCooperative
    | SetAvoidance
    | SetFormation
    | Reset
)


# -------------------------------------------------------------------------------------------- frame
def _frozen(array: np.ndarray) -> np.ndarray:
    array.flags.writeable = False
    return array


@dataclass(frozen=True)
class Frame:
    """The state at ``time`` and the wheel speeds applied from it for one control period.

    Arrays have one row per robot, in scenario order, and are read-only.
    """

    step: int
    time: float
    names: tuple[str, ...]
    roles: tuple[str, ...]
    poses: np.ndarray  # N×3: x, y, theta (wrapped to (-pi, pi])
    wheel_speeds: np.ndarray  # N×2: v_left, v_right after avoidance and saturation (m/s)
    ir_raw: np.ndarray  # N×8: readings 0..1023
    ir_distance: np.ndarray  # N×8: distance each sensor reports (m)
    targets: np.ndarray  # N×2: each robot's target point (the leader's goal, or a follower's slot)
    distance_error: np.ndarray  # N: d
    heading_error: np.ndarray  # N: e
    rewards: np.ndarray  # N: R_l for the leader, R_f for followers
    collisions: np.ndarray  # N: contacts begun so far
    d_s: float
    target: tuple[float, float]
    cooperative: bool
    avoidance: bool
    arrived: bool
    controllers: tuple[str, ...]
    faults: tuple[str | None, ...]
    events: tuple[str, ...] = ()
    obstacles: tuple[BoxObstacle | CylinderObstacle, ...] = field(default=())

    @property
    def robot_count(self) -> int:
        return len(self.names)


@dataclass
class StepProfile:
    """Seconds spent in each stage of ``step()`` over ``steps`` steps (``Simulation(profile=True)``).

    ``sensing`` includes applying queued commands, ``frame`` building the Frame.
    """

    steps: int = 0
    sensing: float = 0.0
    control: float = 0.0
    physics: float = 0.0
    frame: float = 0.0


class _Stopped:
    """What a faulted robot runs until its controller is set again or the simulation resets."""

    name = "stopped"

    def wheel_speeds(self, observation: Observation) -> tuple[float, float]:
        return 0.0, 0.0

    def reset(self) -> None:
        pass


# ------------------------------------------------------------------------------------- simulation
class Simulation:
    """A running scenario. ``submit()`` is thread-safe; ``step()`` belongs to one thread."""

    def __init__(self, scenario: Scenario, *, profile: bool = False) -> None:
        self._commands: queue.SimpleQueue[Command] = queue.SimpleQueue()
        self.profile: StepProfile | None = StepProfile() if profile else None
        self._build(scenario)

    # ------------------------------------------------------------------------- construction
    def _build(self, scenario: Scenario) -> None:
        self.scenario = scenario
        robot = scenario.robot
        self.world = World(
            robot, scenario.arena, scenario.control_period, scenario.substeps, scenario.obstacles
        )
        for config in scenario.robots:
            self.world.add_robot(config.x, config.y, config.theta)
        self.names = tuple(r.name for r in scenario.robots)
        self.roles = tuple(r.role for r in scenario.robots)
        self.followers = len(self.names) - 1
        self.controller_configs: list[ControllerConfig] = [
            scenario.controller_for(i) for i in range(len(self.names))
        ]
        self.controllers: list[Controller] = [make_controller(c, robot) for c in self.controller_configs]
        self.faults: list[str | None] = [None] * len(self.names)
        self.slots: list[Slot] = formation_slots(scenario.formation, self.followers)
        self.formation_shape = scenario.formation.shape
        self.formation_spacing = scenario.formation.spacing
        self.cooperative = scenario.formation.cooperative
        self.avoidance_enabled = scenario.avoidance.enabled
        self.avoidance = BraitenbergLayer(scenario.avoidance, scenario.avoidance.speed_scale)
        self.target = (scenario.target.x, scenario.target.y)
        self.ir_response = IRResponse(robot.ir_max_reading)
        seeds = np.random.SeedSequence(scenario.seed).spawn(2)
        self.ir_noise = IRNoise(
            scenario.sensors.ir_std, int(seeds[0].generate_state(1)[0]), robot.ir_max_reading
        )
        self.position_sensor = PositionSensor(
            scenario.sensors.position_std, scenario.sensors.heading_std, int(seeds[1].generate_state(1)[0])
        )
        self.step_index = 0
        self.time = 0.0
        self._previous_d: list[float] | None = None
        self._events: list[str] = []
        self._obstacles_cache: tuple = tuple(self.world.obstacles)
        self.latest: Frame | None = None

    # ---------------------------------------------------------------------------- commands
    def submit(self, command: Command) -> None:
        """Queue a command for the next step; safe from any thread. Obviously bad values raise now."""
        _precheck(command, self.scenario)
        self._commands.put(command)

    def _apply_pending(self) -> None:
        while True:
            try:
                command = self._commands.get_nowait()
            except queue.Empty:
                return
            try:
                self._apply(command)
            except Exception as error:  # a bad command (or a policy that won't load) must not kill the loop
                self._events.append(f"rejected {type(command).__name__}: {error}")

    def _apply(self, command: Command) -> None:
        if isinstance(command, Reset):
            self._build(command.scenario or self.scenario)
            self._events.append("reset")
        elif isinstance(command, SetTarget):
            if not self.scenario.arena.contains(command.x, command.y):
                raise CommandError(f"target ({command.x:.3f}, {command.y:.3f}) is outside the arena")
            self.target = (float(command.x), float(command.y))
        elif isinstance(command, MoveObstacle):
            self.world.move_obstacle(command.name, command.x, command.y, command.angle)
            self._obstacles_cache = tuple(self.world.obstacles)
        elif isinstance(command, AddObstacle):
            self.world.add_obstacle(command.obstacle)
            self._obstacles_cache = tuple(self.world.obstacles)
        elif isinstance(command, RemoveObstacle):
            self.world.remove_obstacle(command.name)
            self._obstacles_cache = tuple(self.world.obstacles)
        elif isinstance(command, SetController):
            for index in self._resolve(command.who):
                controller = make_controller(command.config, self.scenario.robot)
                self.controllers[index] = controller
                self.controller_configs[index] = command.config
                self.faults[index] = None
        elif isinstance(command, SetCooperative):
            self.cooperative = bool(command.cooperative)
        elif isinstance(command, SetAvoidance):
            self.avoidance_enabled = bool(command.enabled)
        elif isinstance(command, SetFormation):
            self._apply_formation(command)
        else:
            raise CommandError(f"unknown command {command!r}")

    def _apply_formation(self, command: SetFormation) -> None:
        if command.slots is not None:
            if len(command.slots) != self.followers:
                raise CommandError(f"{len(command.slots)} slots for {self.followers} followers")
            self.slots = list(command.slots)
            self.formation_shape = None
            return
        shape = command.shape or self.formation_shape or "wedge"
        spacing = command.spacing if command.spacing is not None else self.formation_spacing
        self.slots = shape_slots(shape, spacing, self.followers)
        self.formation_shape, self.formation_spacing = shape, spacing

    def install_controller(self, index: int, controller: Controller) -> None:
        """Drive robot ``index`` with a controller object, from the thread that steps.

        For environments and tests that set actions themselves (an object whose ``wheel_speeds`` returns
        the agent's action). Lab users swap controllers with the :class:`SetController` command instead.
        """
        if not 0 <= index < len(self.names):
            raise CommandError(f"no robot with index {index}")
        self.controllers[index] = controller
        self.faults[index] = None

    def _resolve(self, who: int | str) -> list[int]:
        if isinstance(who, int):
            if not 0 <= who < len(self.names):
                raise CommandError(f"no robot with index {who}")
            return [who]
        if who == "leader":
            return [0]
        if who in ("follower", "followers"):
            return list(range(1, len(self.names)))
        if who in self.names:
            return [self.names.index(who)]
        raise CommandError(f"no robot or role named {who!r}")

    # -------------------------------------------------------------------------------- stepping
    def step(self) -> Frame:
        """Apply queued commands, sense, control, and advance the world one control period."""
        clock = perf_counter if self.profile is not None else None
        started = clock() if clock else 0.0
        self._apply_pending()
        scenario = self.scenario
        n = len(self.names)
        true_poses = self.world.poses()
        measured = self.position_sensor.measure(true_poses)
        true_distances = self.world.ir_distances(true_poses)
        raw = self.ir_noise.apply(self.ir_response.raw(true_distances))
        sensed = true_distances if self.ir_noise.std == 0 else self.ir_response.distance_from_raw(raw)
        sensed_rows = sensed.tolist()
        if clock:
            sensing_done = clock()

        # Errors: the leader to the goal, each follower to its slot in the leader's measured frame.
        pose_rows = measured.tolist()
        lx, ly, lt = pose_rows[0]
        targets = [self.target]
        targets.extend(slot_position(lx, ly, lt, slot) for slot in self.slots)
        d = [0.0] * n
        e = [0.0] * n
        for i in range(n):
            x, y, theta = pose_rows[i]
            d[i], e[i] = position_errors(x, y, theta, targets[i][0], targets[i][1])
        d_s = sum(d[1:])
        previous = self._previous_d or d
        period = scenario.control_period
        weights = scenario.rewards
        rewards = [leader_reward(e[0], (d[0] - previous[0]) / period, d_s, self.cooperative, weights)]
        rewards.extend(follower_reward(e[i], (d[i] - previous[i]) / period, weights) for i in range(1, n))
        self._previous_d = d

        # Control: position controller, then Braitenberg, then saturation.
        wheels: list[tuple[float, float]] = []
        limit = scenario.robot.max_wheel_speed
        cooperative = self.cooperative
        for i in range(n):
            x, y, theta = pose_rows[i]
            leader_cooperates = cooperative and i == 0
            observation = Observation(
                d[i], e[i], d_s if leader_cooperates else 0.0, leader_cooperates, self.roles[i],
                x, y, theta, targets[i][0], targets[i][1], self.time, tuple(sensed_rows[i]),
            )
            v_left, v_right = self._control(i, observation)
            if self.avoidance_enabled:
                v_left, v_right = self.avoidance.apply(v_left, v_right, sensed_rows[i], i, self.time)
            wheels.append(saturate_wheels(v_left, v_right, limit))
        if clock:
            control_done = clock()

        self.world.step(wheels)
        if clock:
            physics_done = clock()

        poses = true_poses
        poses[:, 2] = [wrap_angle(t) for t in poses[:, 2].tolist()]
        events, self._events = tuple(self._events), []
        frame = Frame(
            step=self.step_index,
            time=self.time,
            names=self.names,
            roles=self.roles,
            poses=_frozen(poses),
            wheel_speeds=_frozen(np.array(wheels)),
            ir_raw=_frozen(raw),
            ir_distance=_frozen(sensed),
            targets=_frozen(np.array(targets)),
            distance_error=_frozen(np.array(d)),
            heading_error=_frozen(np.array(e)),
            rewards=_frozen(np.array(rewards)),
            collisions=_frozen(np.array(self.world.collisions)),
            d_s=d_s,
            target=self.target,
            cooperative=cooperative,
            avoidance=self.avoidance_enabled,
            arrived=d[0] < scenario.target_tolerance,
            controllers=tuple(c.name for c in self.controllers),
            faults=tuple(self.faults),
            events=events,
            obstacles=self._obstacles_cache,
        )
        self.step_index += 1
        self.time = self.step_index * period
        self.latest = frame
        if clock:
            profile = self.profile
            profile.steps += 1
            profile.sensing += sensing_done - started
            profile.control += control_done - sensing_done
            profile.physics += physics_done - control_done
            profile.frame += clock() - physics_done
        return frame

    def _control(self, index: int, observation: Observation) -> tuple[float, float]:
        """The controller's wheel speeds; a controller that raises or returns non-finite stops its robot."""
        try:
            v_left, v_right = self.controllers[index].wheel_speeds(observation)
            v_left, v_right = float(v_left), float(v_right)
        except Exception as error:  # a user's or a policy's bug must not stop the other robots
            return self._fault(index, f"{type(error).__name__}: {error}")
        if not (math.isfinite(v_left) and math.isfinite(v_right)):
            return self._fault(index, f"returned non-finite wheel speeds ({v_left}, {v_right})")
        return v_left, v_right

    def _fault(self, index: int, why: str) -> tuple[float, float]:
        message = f"robot '{self.names[index]}' stopped: controller '{self.controllers[index].name}' {why}"
        self.faults[index] = message
        self.controllers[index] = _Stopped()
        self._events.append(message)
        return 0.0, 0.0

    def run(self, steps: int | None = None) -> list[Frame]:
        """Step ``steps`` times (the scenario's whole duration by default); returns those frames."""
        count = self.scenario.steps if steps is None else steps
        return [self.step() for _ in range(count)]


def _precheck(command: Command, scenario: Scenario) -> None:
    """Reject commands whose values are plainly wrong before they reach the simulation thread."""
    numbers: dict[str, float] = {}
    if isinstance(command, SetTarget | MoveObstacle):
        numbers = {"x": command.x, "y": command.y}
        if isinstance(command, MoveObstacle) and command.angle is not None:
            numbers["angle"] = command.angle
    for name, value in numbers.items():
        if not isinstance(value, int | float) or not math.isfinite(value):
            raise CommandError(f"{type(command).__name__}.{name} must be a finite number, got {value!r}")
    if isinstance(command, SetTarget | MoveObstacle) and not scenario.arena.contains(command.x, command.y):
        raise CommandError(
            f"{type(command).__name__}: ({command.x:.3f}, {command.y:.3f}) is outside the "
            f"{scenario.arena.width} x {scenario.arena.height} m arena"
        )
    if isinstance(command, SetFormation) and command.spacing is not None and not command.spacing > 0:
        raise CommandError(f"formation spacing must be > 0, got {command.spacing}")
