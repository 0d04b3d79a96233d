"""The simulation loop: one object owns the world and advances it one control period per ``step()``.

Per step, for every robot (paper Fig. 3-4): position sensor → errors (d, e) → position controller →
Braitenberg layer → saturation → motors, with the optional liveness fallback after the controller and
the optional shield and reversal hysteresis (in that order) after saturation. Commands (:mod:`khepera_lab.sim.commands`)
queued from any thread are applied between steps, by the thread that calls ``step()``; nothing else
touches the world. Each step hands out an immutable :class:`~khepera_lab.sim.frame.Frame`, the only
thing readers look at.
"""

from __future__ import annotations

import math
import queue
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from time import perf_counter

import numpy as np

from khepera_lab.controllers import BraitenbergLayer, Controller, Observation, make_controller
from khepera_lab.controllers.base import ExternalWheels, StoppedController
from khepera_lab.controllers.shield import map_gaps, shield_wheels
from khepera_lab.controllers.villela import VillelaController
from khepera_lab.model.robot import saturate_wheels, wrap_angle
from khepera_lab.model.scenario import ControllerConfig, FaultsConfig, RobotFault, Scenario, Slot
from khepera_lab.sim.commands import (
    AddObstacle,
    Command,
    CommandError,
    InjectFault,
    MoveObstacle,
    RemoveObstacle,
    Reset,
    SetAvoidance,
    SetController,
    SetCooperative,
    SetFaults,
    SetFormation,
    SetTarget,
    precheck,
)
from khepera_lab.sim.cooperation import WaitGuard
from khepera_lab.sim.fallback import LivenessFallback, PassBy
from khepera_lab.sim.faults import Radio, RobotFaults, SensorFaults
from khepera_lab.sim.formation import (
    formation_errors,
    formation_slots,
    give_way_point,
    position_errors,
    route_heading,
    shape_slots,
)
from khepera_lab.sim.frame import Event, FormationState, Frame, PhysicsError, StepProfile, WorldView, frozen
from khepera_lab.sim.rewards import step_rewards
from khepera_lab.sim.sensors import IRNoise, IRResponse, PositionSensor
from khepera_lab.sim.world import World

__all__ = ["CommandError", "Simulation", "StepProfile", "WorldView"]


@dataclass(frozen=True)
class _Sensed:
    """What one step sensed: true poses (the Frame's), measured pose rows, raw IR and sensed distances."""

    true_poses: np.ndarray
    pose_rows: list[list[float]]
    raw: np.ndarray
    distances: np.ndarray


@dataclass(frozen=True)
class _Decided:
    """What one step decided: wheel speeds per robot, (targets, d, e), rewards, d_s and the d_s seen."""

    wheels: list[tuple[float, float]]
    errors: tuple[list, list, list]
    rewards: list[float]
    d_s: float
    d_s_seen: float


FALLBACK_EXEMPT = (VillelaController, ExternalWheels, StoppedController)
"""Controllers the liveness fallback leaves alone: its own law, whatever sets wheels from outside (an
environment's agent, whose learner must see what its actions do; a robot program on the bridge), and a
robot stopped on purpose. A robot whose motors a fault stopped is left alone too."""


class Simulation:
    """A running scenario. ``submit()`` is thread-safe; ``step()`` and ``observe()`` belong to one thread."""

    def __init__(self, scenario: Scenario, *, profile: bool = False, strict_physics: bool = False) -> None:
        """``strict_physics``: a robot the physics guard had to put back raises :class:`PhysicsError`
        (batch runs stop); otherwise that robot is stopped with an event and the others run on (the lab)."""
        self.strict_physics = strict_physics
        self._commands: queue.SimpleQueue[Command] = queue.SimpleQueue()
        self._submit_lock = threading.Lock()
        self.commands_submitted = 0
        self.commands_applied = 0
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
        self._controller_configs: list[ControllerConfig | None] = list(scenario.controllers_by_robot())
        self.controllers: list[Controller] = [
            make_controller(c, robot) for c in scenario.controllers_by_robot()
        ]
        self._controller_failures: list[str | None] = [None] * len(self.names)
        self._formation = FormationState(
            scenario.formation.shape,
            scenario.formation.spacing,
            formation_slots(scenario.formation, self.followers),
        )
        self.cooperative = scenario.formation.cooperative
        self.wait_guard = WaitGuard(scenario.formation, self.followers, robot.axle_length / 2)
        self._commanded: list[tuple[float, float]] = [(0.0, 0.0)] * len(scenario.robots)
        self._held: list[tuple[float, float]] = [(0.0, 0.0)] * len(scenario.robots)
        self._reversal_asked: list[int] = [0] * len(scenario.robots)
        self.avoidance_enabled = scenario.avoidance.enabled
        self.avoidance_layer = BraitenbergLayer(scenario.avoidance, scenario.avoidance.speed_scale)
        fallback = scenario.fallback
        self.fallback = (
            LivenessFallback(fallback, len(self.names), scenario.control_period) if fallback.enabled else None
        )
        self._fallback_law = VillelaController(fallback.controller, robot.axle_length)
        self.pass_by = (
            PassBy(self.avoidance_layer, robot.max_wheel_speed) if fallback.enabled and fallback.pass_by else None
        )
        self.goal = (scenario.target.x, scenario.target.y)
        start = scenario.robots[0]
        self.frame_heading = self._route_heading((start.x, start.y, start.theta))
        self.ir_response = IRResponse(robot.ir_max_reading)
        seeds = np.random.SeedSequence(scenario.seed).spawn(2)
        self.ir_noise = IRNoise(
            scenario.sensors.ir_std, int(seeds[0].generate_state(1)[0]), robot.ir_max_reading
        )
        self.position_sensor = PositionSensor(
            scenario.sensors.position_std, scenario.sensors.heading_std, int(seeds[1].generate_state(1)[0])
        )
        self._applied_wheels: list[tuple[float, float]] = [(0.0, 0.0)] * len(self.names)
        self.radio: Radio | None = None
        self._set_faults(scenario.faults, step=0)
        self.robot_faults = RobotFaults(scenario.faults, self.names)
        self._silent: list[bool] = [False] * self.followers
        self.step_index = 0
        self.time = 0.0
        self._previous_d: list[float] | None = None
        self._events: list[Event] = []
        self._obstacles_cache: tuple = tuple(self.world.obstacles)
        self.latest: Frame | None = None

    @property
    def slots(self) -> tuple[Slot, ...]:
        return self._formation.slots

    def _set_faults(self, faults: FaultsConfig, step: int) -> None:
        """Sensor and radio faults from now on (their generators seeded by the scenario seed and ``step``)."""
        self.faults = faults
        self.sensor_faults = SensorFaults(faults, self.names, self.ir_response, self.scenario.seed, step)
        previous = getattr(self, "radio", None)
        self.radio = Radio(faults, self.followers, self.scenario.seed, step)
        if previous is not None:  # what each side last heard stays heard
            self.radio.leader_pose_at_follower = previous.leader_pose_at_follower
            self.radio.report_at_leader = previous.report_at_leader
            self.radio.down_heard, self.radio.up_heard = previous.down_heard, previous.up_heard
            self.radio.sent, self.radio.lost = previous.sent, previous.lost

    def _robot_fault(self, fault: RobotFault) -> None:
        index, what = self.robot_faults.apply(fault)
        if fault.kind == "kidnap":
            self.world.set_robot_pose(index, fault.x, fault.y, fault.theta)
        name = self.names[index]
        self._events.append(Event("fault", f"robot '{name}': {what} at t = {self.time:.2f} s", robot=name))

    # ---------------------------------------------------------------------------- commands
    def submit(self, command: Command) -> None:
        """Queue a command for the next step; safe from any thread. Obviously bad values raise now."""
        precheck(command, self.scenario)
        with self._submit_lock:
            self.commands_submitted += 1
            self._commands.put(command)

    def _apply_pending(self) -> None:
        while True:
            try:
                command = self._commands.get_nowait()
            except queue.Empty:
                return
            self.commands_applied += 1
            try:
                self._apply(command)
            except Exception as error:  # a bad command (or a policy that won't load) must not kill the loop
                name = type(command).__name__
                self._events.append(Event("rejected", f"{name}: {error}", command=name))

    def _apply(self, command: Command) -> None:
        match command:
            case SetFaults(faults=faults):
                names = set(self.names)
                for fault in (*faults.robot_faults, *faults.stuck_sensors):
                    if fault.robot not in names:
                        raise CommandError(f"no robot named '{fault.robot}'")
                self._set_faults(faults, self.step_index)
            case InjectFault(fault=fault):
                if fault.robot not in self.names:
                    raise CommandError(f"no robot named '{fault.robot}'")
                if fault.kind == "kidnap" and not self.scenario.arena.contains(
                    fault.x, fault.y, self.scenario.robot.body_radius
                ):
                    raise CommandError(f"({fault.x:.2f}, {fault.y:.2f}) is outside the arena")
                self._robot_fault(fault)
            case Reset(scenario=scenario):
                self._build(scenario or self.scenario)
                self._events.append(Event("reset", f"started scenario '{self.scenario.name}' over"))
            case SetTarget(x=x, y=y):
                if not self.scenario.arena.contains(x, y):
                    raise CommandError(f"target ({x:.3f}, {y:.3f}) is outside the arena")
                self.goal = (float(x), float(y))
                self.frame_heading = self._route_heading(self.world.poses()[0].tolist())
            case MoveObstacle(name=name, x=x, y=y, angle=angle):
                self.world.move_obstacle(name, x, y, angle)
                self._obstacles_cache = tuple(self.world.obstacles)
            case AddObstacle(obstacle=obstacle):
                self.world.add_obstacle(obstacle)
                self._obstacles_cache = tuple(self.world.obstacles)
            case RemoveObstacle(name=name):
                self.world.remove_obstacle(name)
                self._obstacles_cache = tuple(self.world.obstacles)
            case SetController(who=who, config=config):
                for index in self._resolve(who):
                    self.controllers[index] = make_controller(config, self.scenario.robot)
                    self._controller_configs[index] = config
                    self._controller_failures[index] = None
                    self._controller_changed(index)
            case SetCooperative(cooperative=cooperative):
                self.cooperative = bool(cooperative)
            case SetAvoidance(enabled=enabled):
                self.avoidance_enabled = bool(enabled)
            case SetFormation():
                self._apply_formation(command)
            case _:
                raise CommandError(f"unknown command {command!r}")

    def _apply_formation(self, command: SetFormation) -> None:
        current = self._formation
        if command.slots is not None:
            if len(command.slots) != self.followers:
                raise CommandError(f"{len(command.slots)} slots for {self.followers} followers")
            self._formation = FormationState(None, current.spacing, tuple(command.slots))
            return
        shape = command.shape or current.shape or "wedge"
        spacing = command.spacing if command.spacing is not None else current.spacing
        self._formation = FormationState(shape, spacing, tuple(shape_slots(shape, spacing, self.followers)))

    def install_controller(self, index: int, controller: Controller) -> None:
        """Drive robot ``index`` with a controller object, from the thread that steps.

        For environments and tests that set actions themselves (an object whose ``wheel_speeds`` returns
        the agent's action). Lab users swap controllers with the :class:`SetController` command instead.
        """
        if not 0 <= index < len(self.names):
            raise CommandError(f"no robot with index {index}")
        self.controllers[index] = controller
        self._controller_configs[index] = None
        self._controller_failures[index] = None
        self._controller_changed(index)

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

    # -------------------------------------------------------------------------------- observing
    def observe(self, *, ir: bool = False) -> WorldView:
        """The current true poses and the errors the next step will see (no noise, no side effects).

        Environments read this after ``step()`` to build observations and rewards from the same code
        path as the Frames (:func:`khepera_lab.sim.formation.formation_errors`).
        """
        poses = self.world.poses()
        errors = formation_errors(poses.tolist(), self.goal, self._formation.slots, frame_heading=self.frame_heading)
        d_s_seen = self.wait_guard.d_s_seen(errors.d[1:])
        return WorldView(poses, errors, d_s_seen, self.world.ir_distances(poses) if ir else None)

    @property
    def has_pending(self) -> bool:
        """Whether commands wait to be applied."""
        return not self._commands.empty()

    def preview(self) -> Frame:
        """Apply queued commands now and return the world as it is, without stepping (edits made while
        paused show at once). Sensors read without noise, so a preview draws nothing from the seeded
        noise generators; the Frame is marked ``preview``."""
        self._apply_pending()
        poses = self.world.poses()
        distances = self.world.ir_distances(poses)
        targets, d, e, d_s = formation_errors(
            poses.tolist(), self.goal, self._formation.slots, frame_heading=self.frame_heading
        )
        n = len(self.names)
        poses[:, 2] = [wrap_angle(t) for t in poses[:, 2].tolist()]
        frame = self._frame(
            poses,
            wheels=np.zeros((n, 2)),
            raw=self.ir_response.raw(distances),
            sensed=distances,
            errors=(targets, d, e),
            rewards=np.zeros(n),
            d_s=d_s,
            d_s_seen=self.wait_guard.d_s_seen(d[1:]),
            preview=True,
        )
        self.latest = frame
        return frame

    # -------------------------------------------------------------------------------- stepping
    def step(self, before_control: Callable[[np.ndarray], None] | None = None) -> Frame:
        """Apply queued commands, sense, control, and advance the world one control period.

        ``before_control`` is called with this step's raw IR readings (robots × 8, what each robot's
        firmware reports) after sensing and before any controller runs: the simulator bridge hands them
        to external robot programs there and installs their answers as the controllers' output."""
        if self.profile is not None:
            return self._profiled_step(self.profile, before_control)
        self._apply_pending()
        sensed = self._sense()
        if before_control is not None:
            before_control(sensed.raw.copy())
        decided = self._decide(sensed)
        self._move(decided)
        return self._finish(sensed, decided)

    def _profiled_step(self, profile: StepProfile, before_control: Callable[[np.ndarray], None] | None) -> Frame:
        """``step()`` with each stage timed into ``profile`` (``Simulation(profile=True)``)."""
        started = perf_counter()
        self._apply_pending()
        sensed = self._sense()
        if before_control is not None:
            before_control(sensed.raw.copy())
        sensing_done = perf_counter()
        decided = self._decide(sensed)
        control_done = perf_counter()
        self._move(decided)
        physics_done = perf_counter()
        frame = self._finish(sensed, decided)
        profile.steps += 1
        profile.sensing += sensing_done - started
        profile.control += control_done - sensing_done
        profile.physics += physics_done - control_done
        profile.frame += perf_counter() - physics_done
        return frame

    def _sense(self) -> _Sensed:
        """Due robot faults, then the position sensor and the IR ring as the controllers will read them."""
        for fault in self.robot_faults.due(self.time):
            self._robot_fault(fault)
        true_poses = self.world.poses()
        measured = self.position_sensor.measure(true_poses)
        true_distances = self.world.ir_distances(true_poses)
        raw = self.ir_noise.apply(self.ir_response.raw(true_distances))
        if self.sensor_faults.active:
            raw = self.sensor_faults.apply(raw, true_distances)
        clean = self.ir_noise.std == 0 and not self.sensor_faults.active
        sensed = true_distances if clean else self.ir_response.distance_from_raw(raw)
        return _Sensed(true_poses, measured.tolist(), raw, sensed)

    def _decide(self, sensed: _Sensed) -> _Decided:
        """Errors, the radio exchange, d_s, rewards, then every robot's wheel speeds (paper Fig. 3-4)."""
        scenario = self.scenario
        n = len(self.names)
        # Errors: the leader to the goal, each follower to its slot in the leader's measured frame.
        pose_rows = sensed.pose_rows
        slots = self._formation.slots
        targets, d, e, d_s = formation_errors(pose_rows, self.goal, slots, frame_heading=self.frame_heading)
        radio = self.radio
        assert radio is not None
        own_targets, own_d, own_e, reported_d = radio.exchange(self.step_index, self.time, pose_rows, self.goal,
                                                               slots, (targets, d, e), self.frame_heading)
        if scenario.formation.pass_clearance > 0.0:
            own_e = self._give_way(pose_rows, own_targets, own_e, scenario.formation.pass_clearance)
        silent = radio.silent(self.time)
        for k, now in radio.changes(silent, self._silent):
            name = self.names[k + 1]
            what = "dropped from d_s: not heard" if now else "heard again: back in d_s"
            kind = "follower_dropped" if now else "follower_back"
            self._events.append(Event(kind, f"'{name}' {what} at t = {self.time:.2f} s", robot=name))
        self._silent = silent
        for change in self.wait_guard.update(
            self.time, reported_d, pose_rows[1:], self._commanded[1:], pose_rows[0]
        ):
            name = self.names[change.follower + 1]
            what = "left out of d_s" if change.left_out else "back in d_s"
            kind = "follower_dropped" if change.left_out else "follower_back"
            message = f"'{name}' {what}: {change.reason} at t = {self.time:.2f} s"
            self._events.append(Event(kind, message, robot=name))
        d_s_seen = self.wait_guard.d_s_seen(reported_d, exclude=silent)
        cooperative = self.cooperative
        rewards = step_rewards(
            e, d, self._previous_d or d, d_s, cooperative, scenario.rewards, scenario.control_period
        )
        self._previous_d = d

        # Control: position controller, then Braitenberg, then saturation, then the shield and the
        # reversal hold (when on).
        sensed_rows = sensed.distances.tolist()
        wheels: list[tuple[float, float]] = []
        commanded: list[tuple[float, float]] = []
        limit = scenario.robot.max_wheel_speed
        shielded = scenario.safety.enabled
        angles, period = scenario.robot.ir_angles_rad, scenario.control_period
        mapped = self._obstacles_cache if shielded and scenario.safety.known_obstacles else ()
        radius = scenario.robot.body_radius
        fallback = self.fallback
        hold_steps = scenario.smoothing.held_steps(scenario.control_period)
        hold_speed = scenario.smoothing.min_speed * limit

        def shield(v_left: float, v_right: float, row: list[float], known: Sequence) -> tuple[float, float]:
            return saturate_wheels(
                *shield_wheels(v_left, v_right, row, angles, period, scenario.safety, known), limit
            )

        for i in range(n):
            x, y, theta = pose_rows[i]
            leader_cooperates = cooperative and i == 0
            observation = Observation(
                d=own_d[i],
                e=own_e[i],
                d_s=d_s_seen if leader_cooperates else 0.0,
                cooperative=leader_cooperates,
                role=self.roles[i],
                x=x,
                y=y,
                theta=theta,
                target_x=own_targets[i][0],
                target_y=own_targets[i][1],
                time=self.time,
                ir_distance=tuple(sensed_rows[i]),
            )
            v_left, v_right = self._control(i, observation)
            law = self._fallback_drives(i, observation, (v_left, v_right)) if fallback is not None else None
            if law is not None:
                v_left, v_right = law
            if self.avoidance_enabled:
                layered = self.avoidance_layer.apply(v_left, v_right, sensed_rows[i], i, self.time)
                if self.pass_by is not None:
                    layered = self.pass_by.wheels(
                        i, self.time, (v_left, v_right), layered, sensed_rows[i], observation.d, law is not None
                    )
                v_left, v_right = layered
            v_left, v_right = saturate_wheels(v_left, v_right, limit)
            if shielded:
                known = map_gaps(pose_rows[i], mapped, radius) if mapped else ()
                v_left, v_right = shield(v_left, v_right, sensed_rows[i], known)
            if hold_steps:
                # After the shield: the shield's clamp of the forward speed turns a left and a right
                # turn into opposite pivots, a reversal only the shielded command shows. A held
                # command is shielded again with this step's gaps (a pivot closes none).
                held = self._hold_reversal(i, v_left, v_right, hold_steps, hold_speed)
                if shielded and held != (v_left, v_right):
                    held = shield(*held, sensed_rows[i], known)
                v_left, v_right = held
            commanded.append((v_left, v_right))
            wheels.append(self.robot_faults.wheels(i, commanded[-1]))
        self._commanded = commanded
        if fallback is not None:
            for change in fallback.changes():
                name = self.names[change.robot]
                if change.engaged:
                    kind, what = "fallback_on", f"driven by the fallback law: it {change.reason}"
                else:
                    kind, what = "fallback_off", f"back to its controller: {change.reason}"
                self._events.append(Event(kind, f"'{name}' {what} at t = {self.time:.2f} s", robot=name))
        if scenario.robot.limit_acceleration:
            wheels = self._ramp(wheels, scenario.robot.wheel_acceleration * scenario.control_period)
        return _Decided(wheels, (targets, d, e), rewards, d_s, d_s_seen)

    def _move(self, decided: _Decided) -> None:
        """Advance the world one control period with the decided wheel speeds (the physics guard after)."""
        for index in self.world.step(decided.wheels):
            self._physics_fault(index)

    def _finish(self, sensed: _Sensed, decided: _Decided) -> Frame:
        """The Frame of this step (the poses it started from), and the clock moved on."""
        poses = sensed.true_poses
        poses[:, 2] = [wrap_angle(t) for t in poses[:, 2].tolist()]
        frame = self._frame(
            poses,
            wheels=np.array(decided.wheels),
            raw=sensed.raw,
            sensed=sensed.distances,
            errors=decided.errors,
            rewards=np.array(decided.rewards),
            d_s=decided.d_s,
            d_s_seen=decided.d_s_seen,
        )
        self.step_index += 1
        self.time = self.step_index * self.scenario.control_period
        self.latest = frame
        return frame

    def _frame(
        self,
        poses: np.ndarray,
        *,
        wheels: np.ndarray,
        raw: np.ndarray,
        sensed: np.ndarray,
        errors: tuple[list, list, list],
        rewards: np.ndarray,
        d_s: float,
        d_s_seen: float,
        preview: bool = False,
    ) -> Frame:
        """The Frame of the world now, from what this step (or preview) measured; takes the events."""
        targets, d, e = errors
        events, self._events = tuple(self._events), []
        return Frame(
            step=self.step_index,
            time=self.time,
            scenario=self.scenario,
            names=self.names,
            roles=self.roles,
            poses=frozen(poses),
            wheel_speeds=frozen(wheels),
            ir_raw=frozen(raw),
            ir_distance=frozen(sensed),
            target_points=frozen(np.array(targets)),
            distance_error=frozen(np.array(d)),
            heading_error=frozen(np.array(e)),
            rewards=frozen(rewards),
            collisions=frozen(np.array(self.world.collisions)),
            collisions_by_kind=frozen(np.array(self.world.collision_kinds, dtype=int).reshape(-1, 3)),
            d_s=d_s,
            d_s_seen=d_s_seen,
            goal=self.goal,
            formation=self._formation,
            cooperative=self.cooperative,
            avoidance_enabled=self.avoidance_enabled,
            arrived=d[0] < self.scenario.target_tolerance,
            controllers=tuple(c.name for c in self.controllers),
            controller_configs=tuple(self._controller_configs),
            controller_failures=tuple(self._controller_failures),
            events=events,
            obstacles=self._obstacles_cache,
            preview=preview,
            **self._fault_fields(),
            commands_applied=self.commands_applied,
        )

    def _hold_reversal(
        self, index: int, v_left: float, v_right: float, steps: int, least: float
    ) -> tuple[float, float]:
        """Robot ``index``'s command after the reversal hysteresis (:class:`SmoothingConfig`): its last
        obeyed command while a reversal has been asked for ``steps`` control periods or fewer."""
        last_left, last_right = self._held[index]
        reverses = any(
            new * old < 0 and abs(new) >= least and abs(old) >= least
            for new, old in ((v_left, last_left), (v_right, last_right))
        )
        if reverses:
            self._reversal_asked[index] += 1
            if self._reversal_asked[index] <= steps:
                return last_left, last_right
        self._reversal_asked[index] = 0
        self._held[index] = (v_left, v_right)
        return v_left, v_right

    def _ramp(self, wheels: list[tuple[float, float]], most: float) -> list[tuple[float, float]]:
        """Each wheel moved from its last applied speed towards its command by at most ``most`` (m/s)."""
        ramped = []
        for (left, right), (last_left, last_right) in zip(wheels, self._applied_wheels, strict=True):
            ramped.append(
                (
                    last_left + min(most, max(-most, left - last_left)),
                    last_right + min(most, max(-most, right - last_right)),
                )
            )
        self._applied_wheels = ramped
        return ramped

    def _fallback_drives(
        self, index: int, observation: Observation, command: tuple[float, float]
    ) -> tuple[float, float] | None:
        """The fallback law's wheel speeds if the liveness fallback drives robot ``index`` this step
        instead of its controller, else None."""
        fallback = self.fallback
        assert fallback is not None
        if isinstance(self.controllers[index], FALLBACK_EXEMPT) or self.robot_faults.motor_stopped[index]:
            fallback.release(index, "its controller or its motors changed")
            return None
        position = (observation.x, observation.y)
        target = (observation.target_x, observation.target_y)
        law = self._fallback_law.wheel_speeds(observation)
        return law if fallback.decide(index, self.time, position, target, observation.d, command, law) else None

    def _give_way(self, pose_rows: list[list[float]], targets: Sequence, e: Sequence, clearance: float) -> list[float]:
        """Every robot's own heading error ``e`` after :func:`~khepera_lab.sim.formation.give_way_point`:
        a follower whose leader (at the pose it last heard) is in the way to its slot steers round the
        leader's back instead (``FormationConfig.pass_clearance``). Only the heading it steers by
        changes: its target and d stay the slot's, so it never slows for, stops or settles at the point
        it steers by, and the liveness fallback judges it by its slot. A new list."""
        radio = self.radio
        assert radio is not None
        steer = list(e)
        for i in range(1, len(pose_rows)):
            x, y, theta = pose_rows[i]
            leader = radio.leader_pose_at_follower[i - 1] or pose_rows[0]
            aim = give_way_point((x, y), leader, targets[i], clearance)
            if aim is not None:
                steer[i] = position_errors(x, y, theta, aim[0], aim[1])[1]
        return steer

    def _route_heading(self, leader: list[float] | tuple[float, float, float]) -> float | None:
        """The slots' heading from the leader at ``leader`` (x, y, theta) to the goal in the ``route``
        frame; None in the leader's frame (the slots turn with it)."""
        return route_heading(leader, self.goal) if self.scenario.formation.frame == "route" else None

    def _controller_changed(self, index: int) -> None:
        """Robot ``index`` got a new controller (or was stopped): the fallback lets go of it at once, and
        the reversal hysteresis forgets the old controller's command (the new one is obeyed at once)."""
        if self.fallback is not None:
            self.fallback.release(index, "its controller changed")
        self._held[index] = (0.0, 0.0)
        self._reversal_asked[index] = 0

    def _control(self, index: int, observation: Observation) -> tuple[float, float]:
        """The controller's wheel speeds; a controller that raises or returns non-finite stops its robot."""
        try:
            v_left, v_right = self.controllers[index].wheel_speeds(observation)
            v_left, v_right = float(v_left), float(v_right)
        except Exception as error:  # a user's or a policy's bug must not stop the other robots
            return self._stop_robot(index, f"{type(error).__name__}: {error}")
        if not (math.isfinite(v_left) and math.isfinite(v_right)):
            return self._stop_robot(index, f"returned non-finite wheel speeds ({v_left}, {v_right})")
        return v_left, v_right

    def _stop_robot(self, index: int, why: str) -> tuple[float, float]:
        name = self.names[index]
        message = f"robot '{name}' stopped: controller '{self.controllers[index].name}' {why}"
        self._controller_failures[index] = message
        self.controllers[index] = StoppedController()
        self._controller_changed(index)
        self._events.append(Event("robot_stopped", message, robot=name))
        return 0.0, 0.0

    def _fault_fields(self) -> dict[str, object]:
        radio = self.radio
        assert radio is not None
        ages = radio.ages(self.time) if radio.config.radio else [0.0] * self.followers
        return {
            "link_age": (0.0, *(round(a, 9) for a in ages)),
            "dropped": (False, *(s or not w for s, w in zip(self._silent, self.wait_guard.waited_for, strict=True))),
            "robot_faults": tuple(self.robot_faults.describe(i) for i in range(len(self.names))),
            "faults": self.faults,
        }

    def _physics_fault(self, index: int) -> None:
        name = self.names[index]
        why = f"robot '{name}' left the arena or got a non-finite pose at t = {self.time:.2f} s"
        if self.strict_physics:
            raise PhysicsError(f"{why}; the run is stopped (scenario '{self.scenario.name}')")
        message = f"{why}: put back and stopped"
        self._controller_failures[index] = message
        self.controllers[index] = StoppedController()
        self._controller_changed(index)
        self._events.append(Event("robot_stopped", message, robot=name))

    def run(self, steps: int | None = None) -> list[Frame]:
        """Step ``steps`` times (the scenario's whole duration by default); returns those frames."""
        count = self.scenario.steps if steps is None else steps
        return [self.step() for _ in range(count)]
