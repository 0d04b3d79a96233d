"""What a user's gestures mean for the world, as commands: the rules any front end shares.

A drag or a click lands somewhere (clamped into the arena); a new obstacle gets a free name and a place
between the leader and its goal; picking "Villela" or "DDPG" for a role means a particular controller
config. The browser lab calls these and submits what they return; they read only Frames.
"""

from __future__ import annotations

import math

from pydantic import ValidationError

from khepera_lab.controllers.sets import role_controller
from khepera_lab.model.scenario import Arena, BoxObstacle, CylinderObstacle, FaultsConfig, RobotFault, Scenario
from khepera_lab.sim.commands import AddObstacle, CommandError, InjectFault, SetController, SetFaults
from khepera_lab.sim.frame import Frame

CONTROLLER_CHOICES = {"Villela": "villela", "DDPG": "ddpg"}
"""The labels a user picks from, and the controller set each stands for."""
OBSTACLE_KINDS = ("box", "cylinder")
ROBOT_FAULT_KINDS = {"Stop motors": "stop", "Wear wheel": "wheel", "Repair": "repair"}
"""The robot faults a button makes happen at once (a kidnap needs a place: :func:`kidnap`)."""
WORN_WHEEL_FACTOR = 0.5
BLACKOUT_END = 86400.0
"""A blackout switched on live lasts until it is switched off (or a day of simulated time)."""
NEW_BOX_SIZE = 0.15
NEW_CYLINDER_RADIUS = 0.07


def clamp_to_arena(arena: Arena, x: float, y: float, margin: float = 0.0) -> tuple[float, float]:
    """(x, y) moved onto the arena (shrunk by ``margin``) if outside; non-finite values pass through,
    for the command's own check to refuse with a message."""
    if not (math.isfinite(x) and math.isfinite(y)):
        return x, y
    half_w, half_h = arena.width / 2 - margin, arena.height / 2 - margin
    return min(max(float(x), -half_w), half_w), min(max(float(y), -half_h), half_h)


def controller_label(name: str) -> str | None:
    """The choice label of a running controller's name, or None for one users cannot pick."""
    lowered = name.lower()
    for label, controller_set in CONTROLLER_CHOICES.items():
        if lowered.startswith(controller_set):
            return label
    return None


def set_role_controller(frame: Frame, role: str, label: str) -> SetController:
    """The command that drives ``role`` (``leader`` or ``followers``) with the controller ``label``."""
    if label not in CONTROLLER_CHOICES:
        raise ValueError(f"unknown controller {label!r} (known: {', '.join(CONTROLLER_CHOICES)})")
    config = role_controller(
        frame.scenario, "leader" if role == "leader" else "follower", CONTROLLER_CHOICES[label]
    )
    return SetController(role, config)


def new_obstacle(frame: Frame, kind: str) -> AddObstacle:
    """A new box or cylinder, named ``<kind>_<n>`` with the first free n, halfway between the leader and
    its goal (kept 0.1 m inside the walls)."""
    if kind not in OBSTACLE_KINDS:
        raise ValueError(f"unknown obstacle kind {kind!r} (known: {', '.join(OBSTACLE_KINDS)})")
    taken = {o.name for o in frame.obstacles}
    number = 1
    while f"{kind}_{number}" in taken:
        number += 1
    name = f"{kind}_{number}"
    x = (float(frame.poses[0, 0]) + frame.goal[0]) / 2
    y = (float(frame.poses[0, 1]) + frame.goal[1]) / 2
    x, y = clamp_to_arena(frame.scenario.arena, x, y, 0.1)
    obstacle: BoxObstacle | CylinderObstacle
    if kind == "box":
        obstacle = BoxObstacle(name=name, x=x, y=y, width=NEW_BOX_SIZE, height=NEW_BOX_SIZE)
    else:
        obstacle = CylinderObstacle(name=name, x=x, y=y, radius=NEW_CYLINDER_RADIUS)
    return AddObstacle(obstacle)


def faults_command(
    frame: Frame,
    *,
    packet_loss: float,
    latency_steps: int,
    blackout: bool,
    ir_table_noise: bool,
    ir_dropout: float,
) -> SetFaults:
    """The radio and IR faults a panel asks for, on top of the faults in force (stuck sensors kept); a
    blackout switched on starts now, one already on keeps its start. Bad values raise CommandError."""
    current = frame.faults
    window = None
    if blackout:
        window = current.blackout if current.blackout is not None else (min(frame.time, BLACKOUT_END), BLACKOUT_END)
    data = {
        **current.model_dump(),
        "packet_loss": packet_loss,
        "latency_steps": latency_steps,
        "blackout": window,
        "ir_table_noise": ir_table_noise,
        "ir_dropout": ir_dropout,
        "robot_faults": (),
    }
    try:
        return SetFaults(FaultsConfig.model_validate(data))
    except ValidationError as error:
        problem = error.errors()[0]
        field = ".".join(str(part) for part in problem["loc"]) or "faults"
        raise CommandError(f"faults.{field}: {problem['msg']} (got {problem.get('input')!r:.60})") from None


def robot_fault_command(frame: Frame, robot: str, action: str) -> InjectFault:
    """A button's robot fault (``Stop motors``, ``Wear wheel``: the left wheel at half speed, ``Repair``)."""
    if robot not in frame.names:
        raise CommandError(f"no robot named {robot!r:.60}")
    kind = ROBOT_FAULT_KINDS.get(action)
    if kind is None:
        raise CommandError(f"no robot fault named {action!r:.60}")
    return InjectFault(RobotFault(robot=robot, kind=kind, factor=WORN_WHEEL_FACTOR))  # type: ignore[arg-type]


def kidnap(frame: Frame, robot: str, x: float, y: float) -> InjectFault:
    """Move ``robot`` to (x, y) (clamped into the arena), keeping its heading: the kidnapped robot problem."""
    if robot not in frame.names:
        raise CommandError(f"no robot named {robot!r:.60}")
    arena = frame.scenario.arena
    x, y = clamp_to_arena(arena, x, y, margin=frame.scenario.robot.body_radius)
    theta = math.remainder(float(frame.poses[frame.names.index(robot), 2]), 2 * math.pi)
    return InjectFault(RobotFault(robot=robot, kind="kidnap", x=x, y=y, theta=theta))


def floor_point(
    ray_origin: tuple[float, float, float], ray_direction: tuple[float, float, float]
) -> tuple[float, float] | None:
    """Where a view ray meets the floor (z = 0), or None if it does not come down to it."""
    if not ray_direction[2] < -1e-9:
        return None
    t = -ray_origin[2] / ray_direction[2]
    return ray_origin[0] + t * ray_direction[0], ray_origin[1] + t * ray_direction[1]


def live_scenario(frame: Frame, *, robots_at: str = "start") -> Scenario:
    """The scenario of ``frame`` with what users changed live: goal, obstacles, cooperation, avoidance,
    sensor and radio faults, formation and each robot's controller; the robots at their start poses
    (``robots_at="start"``, what Reset restarts from) or where they are now (``"now"``, the layout to save)."""
    scenario = frame.scenario
    data = scenario.model_dump()
    data["target"] = {"x": frame.goal[0], "y": frame.goal[1]}
    data["obstacles"] = [o.model_dump() for o in frame.obstacles]
    data["avoidance"]["enabled"] = frame.avoidance_enabled
    # the live sensor and radio faults; robot faults stay as scheduled
    data["faults"] = {**frame.faults.model_dump(), "robot_faults": data["faults"]["robot_faults"]}
    formation = frame.formation
    data["formation"].update(
        cooperative=frame.cooperative,
        shape=formation.shape,
        spacing=formation.spacing,
        slots=None if formation.shape is not None else [s.model_dump() for s in formation.slots],
    )
    for index, robot in enumerate(data["robots"]):
        config = frame.controller_configs[index]
        if config is not None and config != scenario.controller_for(index):
            robot["controller"] = config.model_dump()
        if robots_at == "now":
            x, y, theta = (float(v) for v in frame.poses[index])
            robot.update(x=x, y=y, theta=theta)
    return Scenario.model_validate(data)
