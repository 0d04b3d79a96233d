"""Scenarios: everything one experiment fixes, as validated pydantic models, in YAML or JSON files.

A scenario fixes the arena, obstacles, robots and their initial poses, the formation slots, the target,
the controllers per role, the Braitenberg layer, sensor noise, reward weights, duration, the control
period Ts, the physics substeps and the seed. Built-in scenarios live in ``khepera_lab/scenarios`` and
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

from khepera_lab.robot import KheperaIV


class ScenarioError(ValueError):
    """A scenario that cannot be loaded or is invalid; the message names the file, field and problem."""


class _Model(BaseModel):
    """Scenario parts are immutable once validated: a running Simulation and every Frame can share them."""

    model_config = ConfigDict(extra="forbid", frozen=True)


class Arena(_Model):
    """A rectangle centred on the origin, with walls of the given thickness outside it."""

    width: float = Field(4.0, gt=0.3, le=100.0, description="inner width along x (m)")
    height: float = Field(3.0, gt=0.3, le=100.0, description="inner height along y (m)")
    wall_thickness: float = Field(0.02, gt=0.0, le=1.0)

    def contains(self, x: float, y: float, margin: float = 0.0) -> bool:
        return abs(x) <= self.width / 2 - margin and abs(y) <= self.height / 2 - margin


class BoxObstacle(_Model):
    kind: Literal["box"] = "box"
    name: str = Field(min_length=1)
    x: float
    y: float
    width: float = Field(gt=0.0, le=100.0)
    height: float = Field(gt=0.0, le=100.0)
    angle: float = 0.0


class CylinderObstacle(_Model):
    kind: Literal["cylinder"] = "cylinder"
    name: str = Field(min_length=1)
    x: float
    y: float
    radius: float = Field(gt=0.0, le=50.0)


Obstacle = Annotated[BoxObstacle | CylinderObstacle, Field(discriminator="kind")]


class ConstantControllerConfig(_Model):
    """Fixed wheel speeds, for kinematics checks and teaching."""

    type: Literal["constant"] = "constant"
    v_left: float = 0.0
    v_right: float = 0.0


class VillelaControllerConfig(_Model):
    """Villela's law (paper eq. 4-5); with ``k_f`` > 0 a cooperative leader also applies eq. 6."""

    type: Literal["villela"] = "villela"
    v_max: float = Field(0.05, gt=0.0, le=1.0)
    omega_max: float = Field(math.pi / 4, gt=0.0, le=20.0)
    k_r: float = Field(0.05, gt=0.0, description="docking radius (m)")
    stop_radius: float = Field(0.02, ge=0.0)
    k_f: float = Field(2.0, ge=0.0, description="cooperative gain on d_s (paper eq. 6), used by a leader")


class DDPGControllerConfig(_Model):
    """A trained DDPG actor, evaluated in numpy.

    ``policy`` drives the robot from (e, d); a cooperative leader uses ``cooperative_policy`` from
    (e_l, d_l, d_s) instead. Each names a shipped policy in ``assets/policies`` or a checkpoint path.
    """

    type: Literal["ddpg"] = "ddpg"
    policy: str = "follower"
    cooperative_policy: str | None = "leader"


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
    front_weights: tuple[float, float, float] = (5.0, 3.0, 2.0)
    side_weight: float = 6.0
    diagonal_weight: float = 4.0
    min_side_distance: float = Field(0.0, ge=0.0)


class RobotConfig(_Model):
    name: str = Field(min_length=1)
    role: Literal["leader", "follower"]
    x: float
    y: float
    theta: float = 0.0
    controller: ControllerConfig | None = Field(
        None, description="overrides the role's controller for this robot"
    )


class Slot(_Model):
    """A follower's place relative to the leader's pose: distance rho (m) and bearing phi (rad)."""

    rho: float = Field(gt=0.0, le=50.0)
    phi: float


FormationShape = Literal["wedge", "line", "column", "diamond", "circle"]


class FormationConfig(_Model):
    shape: FormationShape | None = "wedge"
    spacing: float = Field(0.4, gt=0.0, le=20.0)
    slots: tuple[Slot, ...] | None = None
    cooperative: bool = False

    @model_validator(mode="after")
    def _shape_or_slots(self) -> FormationConfig:
        if self.shape is None and self.slots is None:
            raise ValueError("give either a formation shape or explicit slots")
        return self


class Target(_Model):
    x: float
    y: float


class SensorNoise(_Model):
    ir_std: float = Field(0.0, ge=0.0, description="Gaussian noise on raw IR readings (0..1023 units)")
    position_std: float = Field(0.0, ge=0.0, description="position sensor noise (m)")
    heading_std: float = Field(0.0, ge=0.0, description="position sensor heading noise (rad)")


class RewardWeights(_Model):
    """Reward weights of SPEC §5: R_f = -w_e e² - w_vd v_d;  R_l = -w_e e² - w_vd v_d - w_ds d_s²."""

    follower_e: float = 10.0
    follower_vd: float = 36.0
    leader_e: float = 10.0
    leader_vd: float = 12.0
    leader_ds: float = 10.0


class Scenario(_Model):
    """One experiment, complete: load with :func:`load_scenario`, run with ``Simulation(scenario)``."""

    name: str = Field(min_length=1)
    description: str = ""
    arena: Arena = Field(default_factory=Arena)
    robot: KheperaIV = Field(default_factory=KheperaIV)
    robots: tuple[RobotConfig, ...] = Field(min_length=1)
    formation: FormationConfig = Field(default_factory=FormationConfig)
    target: Target
    obstacles: tuple[Obstacle, ...] = ()
    controllers: RoleControllers = Field(default_factory=RoleControllers)
    avoidance: BraitenbergConfig = Field(default_factory=BraitenbergConfig)
    sensors: SensorNoise = Field(default_factory=SensorNoise)
    rewards: RewardWeights = Field(default_factory=RewardWeights)
    duration: float = Field(60.0, gt=0.0, le=86400.0, description="seconds of simulated time")
    control_period: float = Field(0.05, ge=0.001, le=1.0, description="Ts (s)")
    substeps: int = Field(5, ge=1, le=100, description="physics substeps per control period")
    seed: int = Field(0, ge=0)
    target_tolerance: float = Field(0.05, gt=0.0, description="leader distance that counts as arrived (m)")

    @model_validator(mode="after")
    def _consistent(self) -> Scenario:
        leaders = [r.name for r in self.robots if r.role == "leader"]
        if len(leaders) != 1:
            raise ValueError(f"exactly one robot must have role 'leader', found {len(leaders)}")
        if self.robots[0].role != "leader":
            raise ValueError("the leader must be the first robot in 'robots'")
        _unique([r.name for r in self.robots], "robot")
        _unique([o.name for o in self.obstacles], "obstacle")
        margin = self.robot.body_radius
        for robot in self.robots:
            if not self.arena.contains(robot.x, robot.y, margin):
                raise ValueError(f"robot '{robot.name}' at ({robot.x}, {robot.y}) is outside the arena")
        if not self.arena.contains(self.target.x, self.target.y):
            raise ValueError(f"target ({self.target.x}, {self.target.y}) is outside the arena")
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
    folder = resources.files("khepera_lab.scenarios")
    return sorted(p.name.removesuffix(".yaml") for p in folder.iterdir() if p.name.endswith(".yaml"))


def _format_error(source: str, error: ValidationError) -> str:
    problems = []
    for item in error.errors():
        location = ".".join(str(part) for part in item["loc"]) or "(top level)"
        message = item["msg"].removeprefix("Value error, ")
        given = item.get("input")
        shown = "" if isinstance(given, dict | list) or given is None else f" (got {given!r})"
        problems.append(f"{location}: {message}{shown}")
    return f"{source}: invalid scenario: " + "; ".join(problems)


def scenario_from_dict(data: object, source: str = "scenario") -> Scenario:
    """Validate parsed data as a Scenario, raising ScenarioError with the field named."""
    if not isinstance(data, dict):
        raise ScenarioError(f"{source}: a scenario must be a mapping of fields, got {type(data).__name__}")
    try:
        return Scenario.model_validate(data)
    except ValidationError as error:
        raise ScenarioError(_format_error(source, error)) from None


def load_scenario(name_or_path: str | Path) -> Scenario:
    """A built-in scenario by name, or a YAML/JSON file by path."""
    text_name = str(name_or_path)
    if text_name in builtin_names():
        text = resources.files("khepera_lab.scenarios").joinpath(f"{text_name}.yaml").read_text()
        return scenario_from_dict(yaml.safe_load(text), f"built-in scenario '{text_name}'")
    path = Path(name_or_path)
    if not path.is_file():
        raise ScenarioError(
            f"{path}: no such scenario file, and not a built-in scenario ({', '.join(builtin_names())})"
        )
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as error:
        raise ScenarioError(f"{path}: cannot read: {error}") from None
    try:
        data = json.loads(text) if path.suffix.lower() == ".json" else yaml.safe_load(text)
    except json.JSONDecodeError as error:
        where = f"line {error.lineno}, column {error.colno}"
        raise ScenarioError(f"{path}: not valid JSON at {where}: {error.msg}") from None
    except yaml.YAMLError as error:
        mark = getattr(error, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(error, "problem", None) or str(error).splitlines()[0]
        raise ScenarioError(f"{path}: not valid YAML{where}: {problem}") from None
    return scenario_from_dict(data, str(path))


def save_scenario(scenario: Scenario, path: str | Path) -> Path:
    """Write a scenario as YAML (``.yaml``/``.yml``) or JSON (``.json``); it loads back equal."""
    path = Path(path)
    data = scenario.model_dump(mode="json")
    if path.suffix.lower() == ".json":
        text = json.dumps(data, indent=2) + "\n"
    elif path.suffix.lower() in (".yaml", ".yml"):
        text = yaml.safe_dump(data, sort_keys=False)
    else:
        raise ScenarioError(f"{path}: scenario files end in .yaml, .yml or .json")
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)
    return path
