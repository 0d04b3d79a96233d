"""Scenarios: everything one experiment fixes, as validated pydantic models, in YAML or JSON files.

A scenario fixes the arena, obstacles, robots and their initial poses, the formation slots, the target,
the controllers per role, the Braitenberg layer, sensor noise, reward weights, duration, the control
period Ts, the physics substeps and the seed. Built-in scenarios live in ``khepera_lab/model/scenarios`` and
are loaded by name (``single``, ``formation``, ``obstacles``).
"""

from __future__ import annotations

import json
import math
from importlib import resources
from pathlib import Path
from typing import Annotated, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from khepera_lab.model.robot import KheperaIV
from khepera_lab.model.validation import (
    MAX_FILE_BYTES,
    MAX_OBSTACLES,
    MAX_ROBOT_STEPS,
    MAX_ROBOTS,
    NAME_PATTERN,
    InputError,
    check_depth,
    one_line,
    read_text_file,
    shown,
)

Name = Annotated[str, Field(pattern=NAME_PATTERN)]
"""Names of scenarios, robots and obstacles: safe as parts of file and scene paths."""
Coordinate = Annotated[float, Field(ge=-1000.0, le=1000.0)]
Angle = Annotated[float, Field(ge=-100.0, le=100.0, description="rad")]
Weight = Annotated[float, Field(ge=-1e6, le=1e6)]
Seconds = Annotated[float, Field(ge=0.0, le=86400.0)]


class ScenarioError(ValueError):
    """A scenario that cannot be loaded or is invalid; the message names the file, field and problem."""


class _Model(BaseModel):
    """Scenario parts are immutable once validated: a running Simulation and every Frame can share them."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class Arena(_Model):
    """A rectangle centred on the origin, with walls of the given thickness outside it."""

    width: float = Field(4.0, gt=0.3, le=100.0, description="inner width along x (m)")
    height: float = Field(3.0, gt=0.3, le=100.0, description="inner height along y (m)")
    wall_thickness: float = Field(0.02, gt=0.0, le=1.0)

    def contains(self, x: float, y: float, margin: float = 0.0) -> bool:
        return abs(x) <= self.width / 2 - margin and abs(y) <= self.height / 2 - margin


class BoxObstacle(_Model):
    kind: Literal["box"] = "box"
    name: Name
    x: Coordinate
    y: Coordinate
    width: float = Field(gt=0.0, le=100.0)
    height: float = Field(gt=0.0, le=100.0)
    angle: Angle = 0.0

    @property
    def reach(self) -> float:
        """The radius of the circle around its centre that holds it (m)."""
        return 0.5 * math.hypot(self.width, self.height)


class CylinderObstacle(_Model):
    kind: Literal["cylinder"] = "cylinder"
    name: Name
    x: Coordinate
    y: Coordinate
    radius: float = Field(gt=0.0, le=50.0)

    @property
    def reach(self) -> float:
        return self.radius


Obstacle = Annotated[BoxObstacle | CylinderObstacle, Field(discriminator="kind")]


class ConstantControllerConfig(_Model):
    """Fixed wheel speeds, for kinematics checks and teaching."""

    type: Literal["constant"] = "constant"
    v_left: float = Field(0.0, ge=-10.0, le=10.0)
    v_right: float = Field(0.0, ge=-10.0, le=10.0)


class VillelaControllerConfig(_Model):
    """Villela's law (paper eq. 4-5); with ``k_f`` > 0 a cooperative leader also applies eq. 6."""

    type: Literal["villela"] = "villela"
    v_max: float = Field(0.05, gt=0.0, le=1.0)
    omega_max: float = Field(math.pi / 4, gt=0.0, le=20.0)
    k_r: float = Field(0.05, gt=0.0, le=10.0, description="docking radius (m)")
    stop_radius: float = Field(0.02, ge=0.0, le=10.0)
    k_f: float = Field(
        2.0, ge=0.0, le=100.0, description="cooperative gain on d_s (paper eq. 6), used by a leader"
    )
    floor: float = Field(
        0.0, ge=0.0, le=1.0,
        description="a waiting leader's V never falls below this (m/s; 0: paper eq. 6, which stands it still)",
    )


LIVENESS_LAW_FLOOR = 0.01
"""The fallback law's floor (m/s): the floor of the DDPG leader's law prior
(:data:`khepera_lab.rl.config.LEADER_WAIT_FLOOR`), so that a learned leader taken over while it creeps
towards its goal is crept on, not stood still for the whole ``hold``."""


class FallbackLawConfig(VillelaControllerConfig):
    """The liveness fallback's law: Villela's, with :data:`LIVENESS_LAW_FLOOR` as its floor unless the
    file says otherwise (a fallback section that changes only ``k_f`` keeps the floor)."""

    floor: float = Field(
        LIVENESS_LAW_FLOOR, ge=0.0, le=1.0,
        description="a waiting leader's V never falls below this (m/s; 0: paper eq. 6, which stands it still)",
    )


class DDPGControllerConfig(_Model):
    """A trained DDPG actor, evaluated in numpy.

    ``policy`` drives the robot from (e, d); a cooperative leader uses ``cooperative_policy`` from
    (e_l, d_l, d_s) instead. Each names a shipped policy in ``assets/policies`` or a checkpoint path.
    Inside ``stop_radius`` of its target the robot stops, as Villela's does (0: the actor decides).
    Inside ``settle_radius`` of a target that stands still the robot stops too, and stays stopped until
    its target moves or it is pushed beyond ``settle_release``: it docks at a parked slot without
    dithering round it, and still follows a slot that moves (which a stop radius cannot: it lags).
    """

    type: Literal["ddpg"] = "ddpg"
    policy: str = Field("follower", min_length=1, max_length=300, pattern=r"^[^\x00-\x1f]+$")
    cooperative_policy: str | None = Field("leader", min_length=1, max_length=300, pattern=r"^[^\x00-\x1f]+$")
    stop_radius: float = Field(
        0.0, ge=0.0, le=10.0, description="inside this distance of its target the robot stops (m)"
    )
    settle_radius: float = Field(
        0.0, ge=0.0, le=1.0, description="stop inside this distance of a target that stands still (m)"
    )
    settle_release: float = Field(
        0.04, ge=0.0, le=2.0, description="a settled robot drives again beyond this distance (m)"
    )

    @model_validator(mode="after")
    def _release_beyond_settle(self) -> DDPGControllerConfig:
        if self.settle_release < self.settle_radius:
            raise ValueError(
                f"settle_release ({self.settle_release}) must be at least settle_radius ({self.settle_radius})"
            )
        return self


ControllerConfig = Annotated[
    ConstantControllerConfig | VillelaControllerConfig | DDPGControllerConfig, Field(discriminator="type")
]


class RoleControllers(_Model):
    leader: ControllerConfig = Field(default_factory=VillelaControllerConfig)
    follower: ControllerConfig = Field(default_factory=VillelaControllerConfig)


class BraitenbergConfig(_Model):
    """Obstacle avoidance after the position controller (SPEC §3), weights of the authors' code.

    ``mode`` ``add`` adds the weighted turns to the position controller's wheel speeds (the authors'
    code); ``override`` is the classic Braitenberg vehicle: while a sensor sees something the layer drives
    alone, at ``speed_scale`` on both wheels plus the same turns. ``hold_time`` keeps the robot driving
    straight at ``speed_scale`` for that long after the last detection, so that it clears the obstacle
    before its position controller turns it back (0: the controller's output passes straight through as
    soon as nothing is seen).
    """

    enabled: bool = True
    mode: Literal["add", "override"] = "add"
    hold_time: float = Field(0.0, ge=0.0, le=10.0, description="straight driving after a detection (s)")
    sensing_range: float = Field(0.2, gt=0.0, le=2.0, description="distance of zero closeness (m)")
    speed_scale: float = Field(0.05, gt=0.0, le=1.0, description="V_max the weights multiply (m/s)")
    front_weights: tuple[
        Annotated[float, Field(ge=-100.0, le=100.0)],
        Annotated[float, Field(ge=-100.0, le=100.0)],
        Annotated[float, Field(ge=-100.0, le=100.0)],
    ] = (5.0, 3.0, 2.0)
    side_weight: float = Field(6.0, ge=-100.0, le=100.0)
    diagonal_weight: float = Field(4.0, ge=-100.0, le=100.0)
    min_side_distance: float = Field(0.0, ge=0.0, le=2.0)
    front_blend: float = Field(
        0.0, ge=0.0, le=1.0, description="closeness of the front sensor over which its law fades in (0: a switch)"
    )
    front_release: float = Field(
        0.0, ge=0.0, le=10.0, description="s the front law takes to let go once the front sensor sees less (0: at once)"
    )
    scale_with_speed: bool = Field(False, description="the turn times the forward speed's share of speed_scale")
    side_hold: bool = Field(
        False, description="the back-diagonal sensor continues (never starts) a turn away from its side"
    )


class SafetyConfig(_Model):
    """The shield: a last layer after avoidance and saturation that keeps every IR-seen gap open.

    Each sensor i at body angle phi_i that reads a gap g_i bounds the forward speed v so that the gap
    can shrink by at most ``decay`` of its excess over ``min_gap`` in one control period
    (v·cos phi_i·Ts <= decay·(g_i - min_gap), a discrete control barrier function); the turn rate is
    left as commanded, since a round robot turning on the spot cannot touch anything. Off by default;
    it acts only within a few centimetres of contact, so a run that never comes that close is unchanged.
    ``min_gap`` is what the nearest ray reads, not the true gap: a robot touching another 22.5° off that
    ray (half-way between two sensors) reads 1.5 cm, so the default 2.5 cm keeps two robots about 0.7 cm
    apart at worst.

    Eight rays 45° apart leave gaps: a cylinder of radius under 4.3 cm, or a box's corner, can sit
    between two rays and reach the body unseen (6 of the 120 shielded suite runs of seeds 2-4, three
    layouts in both modes, touched an obstacle so). With ``known_obstacles`` the shield also bounds v by
    the true gap to each obstacle of the arena's map (the world's current obstacles, from the robot's
    *sensed* pose), the same barrier with ``map_min_gap``: what a lab whose obstacles are placed where it
    knows (or a motion-capture arena) can give a robot. Other robots and walls are left to the rays,
    which cannot miss them.
    """

    enabled: bool = False
    min_gap: float = Field(0.025, ge=0.0, le=0.2, description="the ray reading the shield keeps (m)")
    decay: float = Field(0.3, gt=0.0, le=1.0, description="share of the gap's excess one step may close")
    known_obstacles: bool = Field(True, description="also keep the mapped obstacles' true gaps open")
    map_min_gap: float = Field(
        0.005, ge=0.0, le=0.2, description="the true gap to a mapped obstacle the shield keeps (m)"
    )


class SmoothingConfig(_Model):
    """A hysteresis on wheel reversals, after avoidance, saturation and the shield.

    A learned controller, or a controller and the avoidance layer together, can sit on a boundary where
    the command flips from one pivot to the other every step (±0.1 m/s) while the robot stays where it
    is: a two-step limit cycle, not a decision. With ``reversal_hold`` > 0 a command that would reverse
    a wheel (the old and the new command both at least ``min_speed`` of the wheel limit) is replaced by
    the last command obeyed until the reversal has been asked for in every step for longer than
    ``reversal_hold`` (a whole number of control periods, at least one: see :meth:`held_steps`). A
    reversal that persists is obeyed that much later; one that alternates never is, so the robot goes
    on turning the way it was and leaves the boundary. It acts on whatever drives the robot (its
    controller or the liveness fallback's law) and forgets a robot's command when its controller
    changes. The avoidance layer's and the shield's reversals wait too. The shield acts first: where it
    stops a robot's forward motion it turns a left and a right turn into opposite pivots, and a
    flickering IR reading then flips both wheels every step, a reversal only the shielded command
    shows. A held command is shielded again with the step's gaps, so it still cannot close a gap the
    rays see; without the shield nothing bounds what a held command drives into for the length of
    the hold. Off by default (the paper's pipeline); on in the evaluation suite's layouts.
    """

    reversal_hold: float = Field(
        0.0, ge=0.0, le=5.0, description="seconds a wheel reversal must persist before it is obeyed (0: off)"
    )
    min_speed: float = Field(
        0.1, ge=0.0, le=1.0, description="share of the wheel limit below which a command reverses nothing"
    )

    def held_steps(self, control_period: float) -> int:
        """How many control periods a reversal is held: ``reversal_hold`` in periods, halves rounded up
        (as the robot program's ``lround``), at least 1 when the hold is on; 0 when it is off."""
        if self.reversal_hold <= 0:
            return 0
        return max(1, math.floor(self.reversal_hold / control_period + 0.5))


class FallbackConfig(_Model):
    """The liveness fallback: a robot that is stuck is driven by Villela's law until it has made progress.

    A Simplex-style switch (Sha, "Using simplicity to control complexity", IEEE Software 2001), for
    progress rather than safety: a learned controller next to an obstacle, a wall or a parked neighbour
    can meet a point where its command and the avoidance layer's cancel (it pivots towards its target,
    the layer turns it back by as much) and stand there for the rest of the run. A robot is *stuck* when
    its own measured position has moved less than ``move`` within the last ``after`` seconds while it is
    more than ``arrived`` from its target and its controller still commands at least ``min_command``
    on a wheel, or the fallback law would (``standing: law``; see below). A robot is *drifting* away
    when, within the last ``drift_after`` seconds, its own motion took it ``drift`` farther from where
    its target was and it is ``drift`` farther from its target than it was (a follower steering along a
    wall away from a slot that waits for it; a robot merely lagging a target that moves is neither);
    it is handed over as a stuck one is, and counts its ``progress`` from where it was before it drifted;
    it is not handed back for a ``retreat`` (facing away from its target, the law turns it round driving
    forward, which first takes it farther).
    Then ``controller`` (Villela's law, which drives forward while it turns, so that the avoidance layer
    slides it along what it meets; by default with the DDPG leader prior's floor, so that a waiting
    cooperative leader it takes over creeps on as its own network would, instead of standing for the
    whole ``hold``) drives the robot, until it is ``progress`` closer to its target than
    when it got stuck, reaches ``arrived``, is ``retreat`` farther from where its target was when it got
    stuck (the law drove it the wrong way: its controller tries again from there; a follower's slot moves
    with its leader, so the slot's position then is the reference), or ``hold`` seconds have passed.
    Every handover and hand-back is an event of the Frame. The avoidance layer, saturation and the shield
    apply after it as after any controller. Robots driven by Villela's law already, by wheels set from
    outside (an environment's agent, a robot program on the bridge), a stopped controller and a robot
    whose motors a fault stopped are left alone; a robot given another controller is let go at once.

    With ``pass_by`` (the default) the law does not pivot a robot at an obstacle between it and its
    target: :class:`khepera_lab.sim.fallback.PassBy` drives it round the obstacle's boundary instead
    (the hand-back rules are the same).

    Standing still by choice is never overruled. With ``standing: law`` (the default) a robot stands by
    choice when both its controller and the fallback law command less than ``min_command``: a
    cooperative leader whose followers are far enough from their slots that eq. 6 waits, or a robot
    inside the law's stop radius. A learned leader that stops short of its goal while its followers are
    in place is then stuck like any other robot. With ``standing: own`` the controller's command alone
    decides (a controller that commands nothing is never taken over).
    """

    enabled: bool = False
    after: float = Field(2.0, gt=0.0, le=60.0, description="seconds without motion that make a robot stuck")
    move: float = Field(0.01, ge=0.0, le=1.0, description="moving less than this (m) within 'after' is standing still")
    arrived: float = Field(0.05, ge=0.0, le=10.0, description="a robot this close to its target is not stuck (m)")
    min_command: float = Field(
        0.01, ge=0.0, le=1.0, description="the least wheel command (m/s) of a robot that means to move"
    )
    progress: float = Field(0.1, gt=0.0, le=10.0, description="hand back once this much closer to the target (m)")
    retreat: float = Field(
        0.1, ge=0.0, le=10.0,
        description="hand back once this much farther from where the target was when stuck (m; 0: never)",
    )
    hold: float = Field(10.0, gt=0.0, le=600.0, description="hand back after this long at the latest (s)")
    controller: FallbackLawConfig = Field(default_factory=FallbackLawConfig)
    standing: Literal["law", "own"] = Field(
        "law", description="who says a robot stands still by choice: the fallback law too, or its own controller"
    )
    pass_by: bool = Field(
        True, description="drive a robot the law turns into an obstacle past it, along its boundary (PassBy)"
    )
    drift: float = Field(
        0.25, ge=0.0, le=10.0,
        description="driving this much farther from its target within 'drift_after' is drifting away (m; 0: never)",
    )
    drift_after: float = Field(10.0, gt=0.0, le=120.0, description="the window of the drift test (s)")


class RobotConfig(_Model):
    name: Name
    role: Literal["leader", "follower"]
    x: Coordinate
    y: Coordinate
    theta: Angle = 0.0
    controller: ControllerConfig | None = Field(
        None, description="overrides the role's controller for this robot"
    )


class Slot(_Model):
    """A follower's place relative to the leader's pose: distance rho (m) and bearing phi (rad)."""

    rho: float = Field(gt=0.0, le=50.0)
    phi: Angle


FormationShape = Literal["wedge", "line", "column", "diamond", "circle"]


class FormationConfig(_Model):
    """The formation's shape, and how a cooperative leader hears about its followers.

    With cooperation on, the leader is told d_s (paper eq. 7) over the followers it waits for: a
    follower within ``slot_tolerance`` of its slot adds only what exceeds it, and one that cannot move
    (for ``wait_timeout`` seconds it drove its wheels at ``wait_drive`` m/s or more on average, yet its own
    pose changed by less than ``wait_progress``: a stopped motor, a robot pinned against a wall) is left
    out until it moves again, so the leader never waits for what cannot come, and always waits for a
    follower that is coming, however slowly (see :mod:`khepera_lab.sim.cooperation`). One that moves
    but, for ``closing_timeout`` seconds while the leader stood still, came no ``wait_progress`` closer to
    its slot (circling it, pushed off it by an obstacle) is left out until it closes in, when
    ``closing_timeout`` is set (off by default: measured on the suite it brought Villela's cooperative
    arrivals from 25 to 29 of 50, and tripled the shipped DDPG pair's collisions, 5 to 15).
    ``wait_timeout: null`` and ``slot_tolerance: 0`` give eq. 7 exactly. The Frames' ``d_s`` is always
    eq. 7's; what the leader was told is ``d_s_seen``.

    ``frame`` is the frame the slots are placed in. ``leader`` (the paper's): around the leader's pose,
    turning as it turns. ``route``: around the leader's position, facing its goal as seen from where the
    leader stood when the goal was set (the run's start, a reset, or a new target), so a leader that
    pivots at an obstacle, or on the spot at its start, does not swing every slot round with it; the
    slots move only as the leader moves (a virtual structure on the route, not on the leader's body).

    With ``pass_clearance`` > 0 (0 or at least two body radii) a follower whose leader stands in the way
    to its slot (the straight path passes within that distance of the leader's centre, and the follower
    is within 0.4 m of it) steers towards the point that distance beside the leader, behind it, and so
    goes round the leader's back (:func:`khepera_lab.sim.formation.give_way_point`, from the leader's
    pose as the follower heard it). Only the heading it steers by changes: its target, its d, what it
    reports, d_s, the liveness fallback's tests and every metric are the slot's.
    """

    shape: FormationShape | None = "wedge"
    spacing: float = Field(0.4, gt=0.0, le=20.0)
    slots: tuple[Slot, ...] | None = Field(None, max_length=MAX_ROBOTS)
    cooperative: bool = False
    slot_tolerance: float = Field(0.0, ge=0.0, le=1.0, description="m of slot error the leader ignores")
    wait_timeout: float | None = Field(
        10.0, gt=0.0, le=600.0, description="s a driving follower may go without moving before it is not waited for"
    )
    wait_progress: float = Field(0.02, gt=0.0, le=1.0, description="m a follower must move to count as moving")
    wait_drive: float = Field(
        0.005, ge=0.0, le=10.0, description="m/s of mean wheel command that counts as driving its wheels"
    )
    closing_timeout: float | None = Field(
        None, gt=0.0, le=3600.0,
        description="s a moving follower may come no closer to a slot that stands still before it is not waited for",
    )
    frame: Literal["leader", "route"] = Field(
        "leader", description="the slots' frame: the leader's heading, or the route to its goal"
    )
    pass_clearance: float = Field(
        0.0, ge=0.0, le=0.35,
        description="a follower whose leader is in the way to its slot steers this far (m) behind the leader first "
        "(0: straight at its slot, the paper's)",
    )

    @model_validator(mode="after")
    def _shape_or_slots(self) -> FormationConfig:
        if self.shape is None and self.slots is None:
            raise ValueError("give either a formation shape or explicit slots")
        return self


class Target(_Model):
    x: Coordinate
    y: Coordinate


class SensorNoise(_Model):
    ir_std: float = Field(
        0.0, ge=0.0, le=1023.0, description="Gaussian noise on raw IR readings (0..1023 units)"
    )
    position_std: float = Field(0.0, ge=0.0, le=1.0, description="position sensor noise (m)")
    heading_std: float = Field(0.0, ge=0.0, le=math.pi, description="position sensor heading noise (rad)")


class StuckSensor(_Model):
    """One IR sensor of one robot that reports ``distance`` whatever it faces."""

    robot: Name
    sensor: int = Field(ge=0, le=7, description="firmware index 0..7")
    distance: float = Field(0.2, ge=0.0, le=2.0, description="the distance it keeps reporting (m)")


class RobotFault(_Model):
    """Something that happens to one robot at time ``at`` (s): its motors stop, one wheel wears (its speed
    times ``factor``), it is kidnapped (moved to ``x, y, theta``), or it is repaired (all undone)."""

    robot: Name
    kind: Literal["stop", "wheel", "kidnap", "repair"]
    at: float = Field(0.0, ge=0.0, le=86400.0, description="simulated time of the fault (s)")
    wheel: Literal["left", "right"] = "left"
    factor: float = Field(0.5, ge=0.0, le=1.0, description="the worn wheel's share of its speed")
    x: Coordinate = 0.0
    y: Coordinate = 0.0
    theta: float = Field(0.0, ge=-2 * math.pi, le=2 * math.pi)


class FaultsConfig(_Model):
    """Faults, all seeded and off by default (a run with every one off is the run without faults).

    Sensors: ``ir_table_noise`` adds the Webots table's distance-dependent Gaussian noise (std = the
    table's third column × the reading); ``ir_dropout`` is the chance that a sensor reads nothing in a
    step; ``stuck_sensors`` keep reporting one distance. Radio (leader ↔ followers, paper §3): each
    message is lost with ``packet_loss``, arrives ``latency_steps`` control periods late, and none gets
    through during ``blackout`` (start, end in s); the leader's d_s and each follower's view of the
    leader's pose are the last message received. A follower silent for ``drop_timeout`` seconds is left
    out of the leader's d_s (0: never). ``robot_faults`` happen at their times."""

    ir_table_noise: bool = False
    ir_dropout: float = Field(0.0, ge=0.0, le=1.0)
    stuck_sensors: tuple[StuckSensor, ...] = Field((), max_length=100)
    packet_loss: float = Field(0.0, ge=0.0, le=1.0)
    latency_steps: int = Field(0, ge=0, le=200)
    blackout: tuple[Seconds, Seconds] | None = None
    drop_timeout: float = Field(2.0, ge=0.0, le=3600.0, description="s; 0 keeps silent followers in d_s")
    robot_faults: tuple[RobotFault, ...] = Field((), max_length=100)

    @property
    def radio(self) -> bool:
        """Whether any radio fault is on (off: every message arrives at once)."""
        return self.packet_loss > 0 or self.latency_steps > 0 or self.blackout is not None

    @model_validator(mode="after")
    def _blackout_in_order(self) -> FaultsConfig:
        if self.blackout is not None and self.blackout[1] < self.blackout[0]:
            raise ValueError(f"blackout must be (start, end) with start <= end, got {self.blackout}")
        return self


class RewardWeights(_Model):
    """Reward weights of SPEC §5: R_f = -w_e e² - w_vd v_d;  R_l = -w_e e² - w_vd v_d - w_ds d_s²."""

    follower_e: Weight = 10.0
    follower_vd: Weight = 36.0
    leader_e: Weight = 10.0
    leader_vd: Weight = 12.0
    leader_ds: Weight = 10.0


class Scenario(_Model):
    """One experiment, complete: load with :func:`load_scenario`, run with ``Simulation(scenario)``."""

    name: Name
    description: str = Field("", max_length=4000)
    arena: Arena = Field(default_factory=Arena)
    robot: KheperaIV = Field(default_factory=KheperaIV)
    robots: tuple[RobotConfig, ...] = Field(min_length=1, max_length=MAX_ROBOTS)
    formation: FormationConfig = Field(default_factory=FormationConfig)
    target: Target
    obstacles: tuple[Obstacle, ...] = Field((), max_length=MAX_OBSTACLES)
    controllers: RoleControllers = Field(default_factory=RoleControllers)
    avoidance: BraitenbergConfig = Field(default_factory=BraitenbergConfig)
    safety: SafetyConfig = Field(default_factory=SafetyConfig)
    fallback: FallbackConfig = Field(default_factory=FallbackConfig)
    smoothing: SmoothingConfig = Field(default_factory=SmoothingConfig)
    sensors: SensorNoise = Field(default_factory=SensorNoise)
    faults: FaultsConfig = Field(default_factory=FaultsConfig)
    rewards: RewardWeights = Field(default_factory=RewardWeights)
    duration: float = Field(60.0, gt=0.0, le=86400.0, description="seconds of simulated time")
    control_period: float = Field(0.05, ge=0.001, le=1.0, description="Ts (s)")
    substeps: int = Field(5, ge=1, le=100, description="physics substeps per control period")
    seed: int = Field(0, ge=0, le=2**63 - 1)
    target_tolerance: float = Field(
        0.05, gt=0.0, le=10.0, description="leader distance that counts as arrived (m)"
    )

    @model_validator(mode="after")
    def _consistent(self) -> Scenario:
        leaders = [r.name for r in self.robots if r.role == "leader"]
        if len(leaders) != 1:
            raise ValueError(f"exactly one robot must have role 'leader', found {len(leaders)}")
        if self.robots[0].role != "leader":
            raise ValueError("the leader must be the first robot in 'robots'")
        _unique([r.name for r in self.robots], "robot")
        _unique([o.name for o in self.obstacles], "obstacle")
        names = {r.name for r in self.robots}
        for fault in (*self.faults.stuck_sensors, *self.faults.robot_faults):
            if fault.robot not in names:
                raise ValueError(f"faults: no robot named '{fault.robot}'")
        for fault in self.faults.robot_faults:
            if fault.kind == "kidnap" and not self.arena.contains(fault.x, fault.y, self.robot.body_radius):
                raise ValueError(f"faults: kidnap of '{fault.robot}' to ({fault.x}, {fault.y}) is outside the arena")
        clearance, contact = self.formation.pass_clearance, 2.0 * self.robot.body_radius
        if 0.0 < clearance < contact:
            raise ValueError(
                f"formation.pass_clearance {clearance:g}: below two body radii ({contact:.3f} m) a follower "
                "giving way would steer into its leader (0 turns giving way off)"
            )
        margin = self.robot.body_radius
        for robot in self.robots:
            if not self.arena.contains(robot.x, robot.y, margin):
                raise ValueError(f"robot '{robot.name}' at ({robot.x}, {robot.y}) is outside the arena")
        if not self.arena.contains(self.target.x, self.target.y):
            raise ValueError(f"target ({self.target.x}, {self.target.y}) is outside the arena")
        for obstacle in self.obstacles:
            if not self.arena.contains(obstacle.x, obstacle.y):
                raise ValueError(
                    f"obstacle '{obstacle.name}' at ({obstacle.x}, {obstacle.y}) is outside the arena"
                )
            if 2 * obstacle.reach > min(self.arena.width, self.arena.height):
                raise ValueError(f"obstacle '{obstacle.name}' is larger than the arena")
        work = self.steps * len(self.robots) * max(1, self.substeps // 5)
        if work > MAX_ROBOT_STEPS:
            raise ValueError(
                f"duration {self.duration:g} s with {len(self.robots)} robots asks for {work} robot-steps, "
                f"more than {MAX_ROBOT_STEPS}"
            )
        followers = len(self.robots) - 1
        if self.formation.slots is not None and len(self.formation.slots) != followers:
            raise ValueError(
                f"formation has {len(self.formation.slots)} explicit slots for {followers} followers"
            )
        return self

    @property
    def steps(self) -> int:
        """Control steps in the whole run."""
        return max(1, round(self.duration / self.control_period))

    def controller_for(self, index: int) -> ControllerConfig:
        """Robot ``index``'s own controller if it has one, else its role's."""
        robot = self.robots[index]
        if robot.controller is not None:
            return robot.controller
        return self.controllers.leader if robot.role == "leader" else self.controllers.follower

    def controllers_by_robot(self) -> tuple[ControllerConfig, ...]:
        """Every robot's controller config, in robot order."""
        return tuple(self.controller_for(i) for i in range(len(self.robots)))


def _unique(names: list[str], what: str) -> None:
    seen: set[str] = set()
    for name in names:
        if name in seen:
            raise ValueError(f"{what} name '{name}' is used twice")
        seen.add(name)


def builtin_names() -> list[str]:
    """Names of the scenarios shipped with the package."""
    folder = resources.files("khepera_lab.model.scenarios")
    return sorted(p.name.removesuffix(".yaml") for p in folder.iterdir() if p.name.endswith(".yaml"))


def format_validation_error(source: str, error: ValidationError, what: str = "scenario") -> str:
    """A pydantic error as one line: ``source: invalid <what>: field.path: problem (got value); ...``.

    At most three problems are listed; locations and values are cut short and kept on one line.
    """
    problems = []
    items = error.errors()
    for item in items[:3]:
        parts = [part if isinstance(part, int) else one_line(str(part), 40) for part in item["loc"]]
        location = ".".join(str(part) for part in parts) or "(top level)"
        message = one_line(item["msg"].removeprefix("Value error, "), 200)
        given = item.get("input")
        value = "" if isinstance(given, dict | list | tuple) or given is None else f" (got {shown(given)})"
        problems.append(f"{location}: {message}{value}")
    if len(items) > 3:
        problems.append(f"and {len(items) - 3} more")
    return f"{one_line(source, 200)}: invalid {what}: " + "; ".join(problems)


class _PlainLoader(yaml.SafeLoader):
    """PyYAML's safe loader without aliases: an alias can make a small file explode in memory."""

    def compose_node(self, parent, index):  # type: ignore[no-untyped-def]
        if self.check_event(yaml.AliasEvent):
            mark = self.peek_event().start_mark
            raise yaml.YAMLError(f"aliases (*name) are not allowed, at line {mark.line + 1}")
        return super().compose_node(parent, index)


_OPENING = (yaml.MappingStartEvent, yaml.SequenceStartEvent)
_CLOSING = (yaml.MappingEndEvent, yaml.SequenceEndEvent)
MAX_PARSE_DEPTH = 200
"""Nesting refused while the YAML is still a stream of events (the data's own limit, 16, is checked after)."""


def load_yaml(text: str) -> object:
    """YAML text as plain data, without aliases (they can make a small file explode in memory). With
    libyaml (PyYAML's C extension) the events are read once in C to refuse aliases and runaway nesting,
    then the document is built in C: a 640 kB file in a fraction of a second rather than seconds."""
    if not yaml.__with_libyaml__:
        return yaml.load(text, Loader=_PlainLoader)
    depth = 0
    for event in yaml.parse(text, Loader=yaml.CSafeLoader):
        if isinstance(event, yaml.AliasEvent):
            raise yaml.YAMLError(f"aliases (*name) are not allowed, at line {event.start_mark.line + 1}")
        if isinstance(event, _OPENING):
            depth += 1
            if depth > MAX_PARSE_DEPTH:
                raise RecursionError
        elif isinstance(event, _CLOSING):
            depth -= 1
    return yaml.load(text, Loader=yaml.CSafeLoader)


def parse_document(text: str, source: str, *, json_syntax: bool = False) -> object:
    """YAML (or JSON) text as plain data; any syntax problem, alias, bomb or deep nesting in one line."""
    try:
        data = json.loads(text) if json_syntax else load_yaml(text)
    except json.JSONDecodeError as error:
        where = f"line {error.lineno}, column {error.colno}"
        raise ScenarioError(f"{source}: not valid JSON at {where}: {error.msg}") from None
    except yaml.YAMLError as error:
        mark = getattr(error, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(error, "problem", None) or str(error).splitlines()[0]
        raise ScenarioError(f"{source}: not valid YAML{where}: {one_line(problem, 200)}") from None
    except RecursionError:
        raise ScenarioError(f"{source}: nested too deeply") from None
    except (ValueError, OverflowError) as error:  # e.g. an integer of thousands of digits
        raise ScenarioError(f"{source}: a value cannot be read: {one_line(str(error), 120)}") from None
    try:
        check_depth(data, source)
    except InputError as error:
        raise ScenarioError(str(error)) from None
    return data


def scenario_from_dict(data: object, source: str = "scenario") -> Scenario:
    """Validate parsed data as a Scenario, raising ScenarioError with the field named."""
    if not isinstance(data, dict):
        raise ScenarioError(f"{source}: a scenario must be a mapping of fields, got {type(data).__name__}")
    for field, limit in (("robots", MAX_ROBOTS), ("obstacles", MAX_OBSTACLES)):
        items = data.get(field)
        if isinstance(items, list | tuple) and len(items) > limit:  # before validating every one of them
            raise ScenarioError(f"{source}: {field}: {len(items)} given, at most {limit}")
    try:
        check_depth(data, source)
        return Scenario.model_validate(data)
    except ValidationError as error:
        raise ScenarioError(format_validation_error(source, error)) from None
    except (InputError, RecursionError) as error:
        raise ScenarioError(one_line(str(error) or f"{source}: nested too deeply")) from None


def scenario_from_text(content: str | bytes, source: str) -> Scenario:
    """A scenario from a document's text or bytes (YAML, or JSON when ``source`` ends in ``.json``): size,
    encoding, syntax, nesting and every field checked, each problem in one line naming ``source``."""
    if len(content) > MAX_FILE_BYTES:
        raise ScenarioError(f"{source}: more than {MAX_FILE_BYTES} bytes")
    if isinstance(content, bytes):
        try:
            content = content.decode("utf-8")
        except UnicodeDecodeError:
            raise ScenarioError(f"{source}: not UTF-8 text") from None
    data = parse_document(content, source, json_syntax=source.lower().endswith(".json"))
    return scenario_from_dict(data, source)


def scenario_text(scenario: Scenario, suffix: str = ".yaml") -> str:
    """A scenario as the text of a ``.yaml``/``.yml`` or ``.json`` document; it loads back equal."""
    data = scenario.model_dump(mode="json")
    if suffix.lower() == ".json":
        return json.dumps(data, indent=2) + "\n"
    if suffix.lower() in (".yaml", ".yml"):
        return yaml.safe_dump(data, sort_keys=False)
    raise ScenarioError(f"scenario files end in .yaml, .yml or .json, not {shown(suffix)}")


def load_scenario(name_or_path: str | Path) -> Scenario:
    """A built-in scenario by name, or a YAML/JSON file by path."""
    text_name = str(name_or_path)
    if text_name in builtin_names():
        text = resources.files("khepera_lab.model.scenarios").joinpath(f"{text_name}.yaml").read_text()
        return scenario_from_dict(yaml.safe_load(text), f"built-in scenario '{text_name}'")
    path = Path(name_or_path)
    try:
        text = read_text_file(path, "scenario")
    except InputError as error:
        if not path.exists():
            raise ScenarioError(
                f"{shown(text_name)}: no such scenario file, and not a built-in scenario "
                f"({', '.join(builtin_names())})"
            ) from None
        raise ScenarioError(str(error)) from None
    return scenario_from_text(text, str(path))


def save_scenario(scenario: Scenario, path: str | Path) -> Path:
    """Write a scenario as YAML (``.yaml``/``.yml``) or JSON (``.json``); it loads back equal."""
    path = Path(path)
    if path.suffix.lower() not in (".json", ".yaml", ".yml"):
        raise ScenarioError(f"{path}: scenario files end in .yaml, .yml or .json")
    text = scenario_text(scenario, path.suffix)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)
    return path
