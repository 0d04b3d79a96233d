"""Faults a teacher can throw at a formation: noisy or broken sensors, a lossy radio, failing robots.

Three parts, each seeded from the scenario's seed with its own stream and each doing nothing at all
(drawing no random number) while its faults are off, so a run without faults is bit-identical to one
with every fault at zero:

* :class:`SensorFaults`: the Webots table's distance-dependent IR noise (its third column: std as a
  fraction of the reading), dropout (a sensor reads nothing), stuck sensors;
* :class:`Radio`: the leader ↔ follower messages of paper §3. Each step the leader sends its pose to
  each follower and each follower its distance error to the leader; a message is lost with ``packet_loss``,
  arrives ``latency_steps`` periods late, and nothing gets through during ``blackout``. What each side
  uses is the last message it received: a follower places its slot around the leader's last reported
  pose and reports its distance to it; the leader sums its followers' last reports into d_s. A follower the leader
  has not heard for ``drop_timeout`` seconds is dropped from d_s;
* :class:`RobotFaults`: a robot's motors stop, one wheel wears, the robot is kidnapped, or repaired, at
  the scheduled time or at once (a command from the lab).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence

import numpy as np

from khepera_lab.model.scenario import FaultsConfig, RobotFault, Slot
from khepera_lab.sim.formation import formation_errors
from khepera_lab.sim.sensors import IRResponse, ir_noise_table

Pose = tuple[float, float, float]


def _rng(seed: int, stream: int, step: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, 0xFA017, stream, step]))


class SensorFaults:
    """IR table noise, dropout and stuck sensors, applied to the raw readings of every robot."""

    def __init__(self, config: FaultsConfig, names: Sequence[str], response: IRResponse, seed: int, step: int = 0):
        self.config = config
        self.response = response
        self._rng = _rng(seed, 1, step)
        self._noise_distance, self._noise_fraction = ir_noise_table()
        self._stuck = [(list(names).index(s.robot), s.sensor, s.distance) for s in config.stuck_sensors]
        self.active = config.ir_table_noise or config.ir_dropout > 0 or bool(self._stuck)
        self.dropped = 0
        """Sensor readings lost to dropout so far."""

    def apply(self, raw: np.ndarray, true_distance: np.ndarray) -> np.ndarray:
        """The faulty raw readings (n × 8, 0..max) from the clean (or scenario-noised) ``raw``."""
        if not self.active:
            return raw
        raw = np.array(raw, dtype=float)
        if self.config.ir_table_noise:
            fraction = np.interp(true_distance, self._noise_distance, self._noise_fraction)
            raw = raw + self._rng.normal(0.0, 1.0, size=raw.shape) * fraction * raw
        if self.config.ir_dropout > 0:
            lost = self._rng.random(raw.shape) < self.config.ir_dropout
            raw[lost] = self.response.background
            self.dropped += int(lost.sum())
        for robot, sensor, distance in self._stuck:
            raw[robot, sensor] = float(self.response.raw(np.array([distance]))[0])
        return np.clip(np.rint(raw), 0, self.response.max_reading)


class Radio:
    """The leader ↔ follower messages and what each side last heard (see the module docstring)."""

    def __init__(self, config: FaultsConfig, followers: int, seed: int, step: int = 0) -> None:
        self.config = config
        self.followers = followers
        self._rng = _rng(seed, 2, step)
        self._down: list[deque[tuple[int, Pose]]] = [deque() for _ in range(followers)]
        self._up: list[deque[tuple[int, float]]] = [deque() for _ in range(followers)]
        self.leader_pose_at_follower: list[Pose | None] = [None] * followers
        self.report_at_leader: list[float | None] = [None] * followers
        self.down_heard: list[float] = [0.0] * followers
        self.up_heard: list[float] = [0.0] * followers
        self.sent = 0
        self.lost = 0

    def _send(self, queue: deque, step: int, time: float, payload: object) -> None:
        config = self.config
        self.sent += 1
        blocked = config.blackout is not None and config.blackout[0] <= time < config.blackout[1]
        if blocked or (config.packet_loss > 0 and self._rng.random() < config.packet_loss):
            self.lost += 1
            return
        queue.append((step + config.latency_steps, payload))

    def _carry(
        self, queues: list[deque], views: list, heard: list[float], step: int, time: float, payloads: Sequence
    ) -> list:
        """Send one message per follower over one direction; returns the last one each receiver has."""
        for k, payload in enumerate(payloads):
            if views[k] is None:  # at the start everyone knows where everyone starts
                views[k] = payload
            if not self.config.radio:
                views[k], heard[k] = payload, time
                continue
            self._send(queues[k], step, time, payload)
            queue = queues[k]
            while queue and queue[0][0] <= step:
                views[k] = queue.popleft()[1]
                heard[k] = time
        return [view for view in views if view is not None]

    def downlink(self, step: int, time: float, leader_pose: Pose) -> list[Pose]:
        """The leader sends its pose; returns the pose each follower now believes the leader has."""
        poses = [leader_pose] * self.followers
        return self._carry(self._down, self.leader_pose_at_follower, self.down_heard, step, time, poses)

    def uplink(self, step: int, time: float, follower_d: Sequence[float]) -> list[float]:
        """Each follower reports its distance to its slot; returns the last report the leader has of each."""
        return self._carry(self._up, self.report_at_leader, self.up_heard, step, time, list(follower_d))

    def exchange(
        self,
        step: int,
        time: float,
        pose_rows: list[list[float]],
        goal: tuple[float, float],
        slots: Sequence[Slot],
        errors: tuple[list, list, list],
        frame_heading: float | None = None,
    ) -> tuple[list, list, list, list[float]]:
        """One control period of radio traffic (paper §3): a follower's slot is placed around the leader's
        pose as it last heard it, each follower reports its distance to that slot, and the leader gets the
        last reports it received. ``errors`` are the true (targets, d, e); ``frame_heading`` is the slots'
        heading in the ``route`` frame (None: the leader's, as heard). Returns what each robot works from
        (targets, d, e) and the followers' distances as the leader knows them."""
        targets, d, e = errors
        if not self.followers:
            return targets, d, e, []
        if not self.config.radio:  # a perfect radio: everyone knows everything at once
            self.downlink(step, time, tuple(pose_rows[0]))  # type: ignore[arg-type]
            return targets, d, e, self.uplink(step, time, d[1:])
        leader_views = self.downlink(step, time, tuple(pose_rows[0]))  # type: ignore[arg-type]
        own_targets, own_d, own_e, _ = formation_errors(pose_rows, goal, slots, leader_views, frame_heading)
        return own_targets, own_d, own_e, self.uplink(step, time, own_d[1:])

    @staticmethod
    def changes(silent: list[bool], before: list[bool]) -> list[tuple[int, bool]]:
        """(follower index, now silent) for each follower whose silence changed."""
        return [(k, now) for k, (now, was) in enumerate(zip(silent, before, strict=True)) if now != was]

    def ages(self, time: float) -> list[float]:
        """Per follower, how old (s) the older of its two last messages is."""
        return [max(time - up, time - down) for up, down in zip(self.up_heard, self.down_heard, strict=True)]

    def silent(self, time: float) -> list[bool]:
        """Per follower, whether the leader has not heard it for longer than ``drop_timeout``."""
        timeout = self.config.drop_timeout
        if timeout <= 0:
            return [False] * self.followers
        return [time - heard > timeout + 1e-9 for heard in self.up_heard]


class RobotFaults:
    """The scheduled robot faults of a run, and the state they leave each robot in."""

    def __init__(self, config: FaultsConfig, names: Sequence[str]) -> None:
        self.names = tuple(names)
        self._pending = sorted(config.robot_faults, key=lambda fault: fault.at)
        """Scheduled faults not yet due, earliest first."""
        self.motor_stopped = [False] * len(names)
        self.wheel_factor = [(1.0, 1.0)] * len(names)

    def due(self, time: float) -> list[RobotFault]:
        """The scheduled faults whose time has come (each returned once)."""
        due = []
        while self._pending and self._pending[0].at <= time + 1e-9:
            due.append(self._pending.pop(0))
        return due

    @property
    def next_at(self) -> float:
        """When the next scheduled fault is due (s; infinity when none is left)."""
        return self._pending[0].at if self._pending else math.inf

    def apply(self, fault: RobotFault) -> tuple[int, str]:
        """Record ``fault``'s effect on motors and wheels; returns the robot index and a description
        (a kidnap is the caller's to carry out: it moves the robot in the world)."""
        index = self.names.index(fault.robot)
        if fault.kind == "stop":
            self.motor_stopped[index] = True
            return index, "motors stopped"
        if fault.kind == "wheel":
            factors = (fault.factor, 1.0) if fault.wheel == "left" else (1.0, fault.factor)
            self.wheel_factor[index] = factors
            return index, f"{fault.wheel} wheel worn to {fault.factor:.0%}"
        if fault.kind == "kidnap":
            return index, f"kidnapped to ({fault.x:.2f}, {fault.y:.2f})"
        self.motor_stopped[index] = False
        self.wheel_factor[index] = (1.0, 1.0)
        return index, "repaired"

    def wheels(self, index: int, wheels: tuple[float, float]) -> tuple[float, float]:
        """What robot ``index``'s wheels deliver of the commanded speeds."""
        if self.motor_stopped[index]:
            return 0.0, 0.0
        left, right = self.wheel_factor[index]
        return wheels[0] * left, wheels[1] * right

    def describe(self, index: int) -> str | None:
        """The robot's standing faults (``motors stopped``, ``left wheel at 50%``, both), or None."""
        parts = ["motors stopped"] if self.motor_stopped[index] else []
        if self.wheel_factor[index] != (1.0, 1.0):
            left, right = self.wheel_factor[index]
            parts.append(f"{'left' if left < 1 else 'right'} wheel at {min(left, right):.0%}")
        return ", ".join(parts) or None


class BatchedRobotFaults:
    """:class:`RobotFaults` for N worlds: each world's scheduled faults are its own ``RobotFaults`` (the
    same rules), and what they leave the robots in is kept as arrays for the batched step: motors
    stopped (worlds, robots) and wheel factors (worlds, robots, 2). Only worlds with a fault due are
    visited; a world without faults costs nothing."""

    def __init__(self, worlds: int, names: Sequence[str]) -> None:
        self.names = tuple(names)
        self._faults: list[RobotFaults | None] = [None] * worlds
        self._next = np.full(worlds, np.inf)
        self.motor_stopped = np.zeros((worlds, len(names)), dtype=bool)
        self.wheel_factor = np.ones((worlds, len(names), 2))

    def set(self, world: int, faults: Sequence[RobotFault], names: Sequence[str] | None = None) -> None:
        """World ``world`` starts again with these scheduled faults (none: healthy robots), its robots
        called ``names`` (by default the batch's)."""
        self.motor_stopped[world] = False
        self.wheel_factor[world] = 1.0
        if not faults:
            self._faults[world], self._next[world] = None, np.inf
            return
        scheduled = RobotFaults(FaultsConfig(robot_faults=list(faults)), names or self.names)
        self._faults[world], self._next[world] = scheduled, scheduled.next_at

    def due(self, time: np.ndarray, worlds: np.ndarray | None = None) -> list[tuple[int, int, RobotFault]]:
        """Apply the faults due by each world's ``time`` (worlds,) in the boolean mask ``worlds``;
        returns the (world, robot index, fault) of each applied, in order (a kidnap is the caller's to
        carry out)."""
        ready = time >= self._next - 1e-9
        if worlds is not None:
            mask = np.asarray(worlds)
            if mask.dtype != bool or mask.shape != ready.shape:
                raise ValueError(f"worlds must be a boolean mask of shape {ready.shape}")
            ready &= mask
        applied = []
        for world in np.flatnonzero(ready).tolist():
            faults = self._faults[world]
            assert faults is not None
            for fault in faults.due(float(time[world])):
                index, _ = faults.apply(fault)
                applied.append((world, index, fault))
            self.motor_stopped[world] = faults.motor_stopped
            self.wheel_factor[world] = faults.wheel_factor
            self._next[world] = faults.next_at
        return applied

    def wheels(self, commanded: np.ndarray) -> np.ndarray:
        """What every robot's wheels deliver of the commanded speeds (worlds, robots, 2)."""
        return np.where(self.motor_stopped[..., None], 0.0, commanded * self.wheel_factor)


# ------------------------------------------------------------------------------ command-line options
SCALAR_FIELDS = ("ir_table_noise", "ir_dropout", "packet_loss", "latency_steps", "blackout", "drop_timeout")


def fault_options(base: FaultsConfig, assignments: Sequence[str], robot_faults: Sequence[str] = ()) -> FaultsConfig:
    """``base`` with ``FIELD=VALUE`` assignments (``packet_loss=0.3``, ``blackout=5,20``,
    ``ir_table_noise=true``) and robot faults written ``ROBOT:KIND@SECONDS`` (``follower_1:stop@5``,
    ``follower_2:wheel@3``, kind one of stop, wheel, repair); every value checked by the model, a bad one
    refused in one line naming it."""
    from pydantic import ValidationError

    from khepera_lab.model.validation import InputError, shown

    data = base.model_dump()
    for assignment in assignments:
        name, sep, text = assignment.partition("=")
        name = name.strip()
        if not sep or name not in SCALAR_FIELDS:
            known = ", ".join(SCALAR_FIELDS)
            raise InputError(f"--fault {shown(assignment)}: expected FIELD=VALUE, FIELD one of {known}")
        text = text.strip()
        if name == "blackout":
            parts = text.split(",")
            try:
                data[name] = None if text.lower() in ("", "none") else [float(p) for p in parts]
            except ValueError:
                raise InputError(f"--fault blackout: expected START,END in seconds, got {shown(text)}") from None
        elif name == "ir_table_noise":
            if text.lower() not in ("true", "false", "on", "off", "1", "0"):
                raise InputError(f"--fault ir_table_noise: expected true or false, got {shown(text)}")
            data[name] = text.lower() in ("true", "on", "1")
        else:
            data[name] = text
    for spec in robot_faults:
        robot, sep, rest = spec.partition(":")
        kind, at_sep, at = rest.partition("@")
        if not sep or kind not in ("stop", "wheel", "repair"):
            raise InputError(f"--robot-fault {shown(spec)}: expected ROBOT:KIND@SECONDS, KIND stop, wheel or repair")
        data["robot_faults"] = [*data["robot_faults"], {"robot": robot, "kind": kind, "at": at if at_sep else 0.0}]
    try:
        return FaultsConfig.model_validate(data)
    except ValidationError as error:
        first = error.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "faults"
        raise InputError(f"--fault {where}: {first['msg']} (got {shown(first.get('input'))})") from None
