"""Software in the loop: the robot program of ``deploy/khepera4``, built for the simulator bridge, driving a
scenario's robots (one process per robot, their radio over UDP on loopback), beside the same scenario run
by the lab's own Python controllers.

This is how a user gains confidence before the first run on the table: the exported policy, the C
observation, odometry, avoidance, shield, radio and wait guard are the code that will run on the robot, and
the closed loop they make is compared with the one the lab trained and evaluated. What it cannot check is
the hardware below ``robot_io.h`` (see ``deploy/khepera4/README.md``).
"""

from __future__ import annotations

import shutil
import socket
import subprocess
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from khepera_lab.controllers.sets import ddpg_leader
from khepera_lab.deploy.bridge import BridgeError, SimulatorBridge, bridge_scenario
from khepera_lab.deploy.c_source import write_c
from khepera_lab.deploy.policy import ExportError, load_exportable, output_folder
from khepera_lab.experiments.runs import run_scenario
from khepera_lab.model.assets import assets_dir
from khepera_lab.model.scenario import (
    BraitenbergConfig,
    ControllerConfig,
    DDPGControllerConfig,
    SafetyConfig,
    Scenario,
    SmoothingConfig,
)
from khepera_lab.sim.formation import formation_slots
from khepera_lab.sim.frame import Frame


def program_folder() -> Path:
    """The robot program's sources: the wheel's packaged copy, or ``deploy/khepera4`` of the checkout."""
    packaged = Path(__file__).resolve().parents[1] / "_deploy" / "khepera4"
    return packaged if packaged.is_dir() else assets_dir().parent / "deploy" / "khepera4"


def check_portable(scenario: Scenario) -> None:
    """Refuse a scenario whose settings the robot program does not port (one line naming them): it runs
    the authors' additive avoidance layer with its default weights, the IR shield with its default gap,
    the reversal hysteresis with its default speed, the wait guard without the closing rule, and slots
    in the leader's frame; it has neither the followers' giving way nor the liveness fallback."""
    problems = []
    avoidance = scenario.avoidance.model_dump(exclude={"enabled"})
    if avoidance != BraitenbergConfig().model_dump(exclude={"enabled"}):
        problems.append("avoidance settings other than the defaults")
    safety = scenario.safety
    defaults = SafetyConfig()
    if safety.enabled and (safety.min_gap, safety.decay) != (defaults.min_gap, defaults.decay):
        problems.append("safety.min_gap or safety.decay other than the defaults")
    if scenario.formation.closing_timeout is not None:
        problems.append("formation.closing_timeout (the closing rule is not ported)")
    if scenario.formation.pass_clearance > 0:
        problems.append("formation.pass_clearance (the robot program steers straight at its slot)")
    if scenario.fallback.enabled:
        problems.append("fallback.enabled (the liveness fallback is not ported)")
    if scenario.formation.frame != "leader":
        problems.append("formation.frame 'route' (the robot program places slots in the leader's frame)")
    if scenario.robot.limit_acceleration:
        problems.append("robot.limit_acceleration")
    if scenario.smoothing.reversal_hold > 0 and scenario.smoothing.min_speed != SmoothingConfig().min_speed:
        problems.append("smoothing.min_speed other than the default")
    if problems:
        raise ExportError(f"scenario '{scenario.name}': the robot program does not port {', '.join(problems)}")


def build_program(policy: str | Path, build: Path, make: str = "make") -> Path:
    """Export ``policy`` as C into ``build`` and build the simulator program with it; its path."""
    if shutil.which(make) is None:
        raise ExportError(f"building the robot program needs {make!r} and a C compiler")
    folder = output_folder(build)
    write_c(load_exportable(policy), output_folder(folder / "policy_c"))
    done = subprocess.run(
        [make, "-s", "-C", str(program_folder()), "sim", f"POLICY={folder / 'policy_c'}", f"BUILD={folder}"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    if done.returncode != 0:
        raise ExportError(f"make sim failed: {' '.join((done.stderr or done.stdout).split())[:400]}")
    return folder / "khepera4-sim"


def _free_udp_ports(count: int) -> list[int]:
    sockets = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(count)]
    try:
        for each in sockets:
            each.bind(("127.0.0.1", 0))
        return [each.getsockname()[1] for each in sockets]
    finally:
        for each in sockets:
            each.close()


def program_commands(
    scenario: Scenario,
    leader_program: Path,
    follower_program: Path,
    bridge_port: int,
    radio_ports: Sequence[int],
    log_folder: Path | None = None,
) -> list[list[str]]:
    """The command line of each robot's program (leader first) for ``scenario`` on this bridge."""
    names = [robot.name for robot in scenario.robots]
    followers = len(names) - 1
    common = ["--bridge", f"127.0.0.1:{bridge_port}", "--period", repr(scenario.control_period),
              "--wheel-limit", repr(scenario.robot.max_wheel_speed)]  # fmt: skip
    if not scenario.avoidance.enabled:
        common.append("--no-avoidance")
    if not scenario.safety.enabled:
        common.append("--no-shield")
    if scenario.smoothing.reversal_hold > 0:
        common += ["--reversal-hold", repr(scenario.smoothing.reversal_hold)]
    radio = ["--bind", "127.0.0.1", "--radio-wait-ms", "10000"]

    def log(name: str) -> list[str]:
        return ["--log", str(log_folder / f"{name}.csv")] if log_folder is not None else []

    formation = scenario.formation
    leader = [str(leader_program), "--role", "leader", "--name", names[0], *common, *log(names[0]),
              "--target", f"{scenario.target.x!r},{scenario.target.y!r}"]  # fmt: skip
    if followers:
        leader += ["--listen", str(radio_ports[0]), *radio]
        leader += [arg for k in range(followers) for arg in ("--peer", f"127.0.0.1:{radio_ports[k + 1]}")]
    if formation.cooperative:
        leader += ["--cooperative", "--slot-tolerance", repr(formation.slot_tolerance)]
        leader += ["--wait-timeout", repr(formation.wait_timeout or 0.0)]
        leader += ["--wait-progress", repr(formation.wait_progress), "--wait-drive", repr(formation.wait_drive)]
        leader += ["--drop-timeout", repr(scenario.faults.drop_timeout)]
    leader_config = scenario.controllers.leader
    if isinstance(leader_config, DDPGControllerConfig) and leader_config.settle_radius > 0:
        leader += ["--settle-radius", repr(leader_config.settle_radius)]
        leader += ["--settle-release", repr(leader_config.settle_release)]
    commands = [leader]
    for k, slot in enumerate(formation_slots(formation, followers)):
        follower = [str(follower_program), "--role", "follower", "--name", names[k + 1], *common]
        follower += [*log(names[k + 1]), "--index", str(k), "--slot", f"{slot.rho!r},{slot.phi!r}"]
        follower += ["--listen", str(radio_ports[k + 1]), *radio, "--peer", f"127.0.0.1:{radio_ports[0]}"]
        commands.append(follower)
    return commands


def ddpg_scenario(scenario: Scenario, follower_policy: str, leader_policy: str) -> Scenario:
    """The scenario with every robot on the DDPG policies the programs were built with (the leader as
    the lab drives a DDPG leader: parked at its goal, :func:`~khepera_lab.controllers.sets.ddpg_leader`)."""
    data = scenario.model_dump()
    leader: ControllerConfig = ddpg_leader(policy=follower_policy, cooperative_policy=leader_policy)
    follower: ControllerConfig = DDPGControllerConfig(policy=follower_policy, cooperative_policy=None)
    data["controllers"] = {"leader": leader.model_dump(), "follower": follower.model_dump()}
    for robot in data["robots"]:
        robot["controller"] = None
    return Scenario.model_validate(data)


@dataclass(frozen=True)
class LoopComparison:
    """The Python run and the robot programs' run of one scenario, and how far apart they are."""

    reference: list[Frame]
    programs: list[Frame]

    @property
    def position_error(self) -> np.ndarray:
        """Per step and robot, the distance (m) between the two runs' positions."""
        a = np.array([f.poses[:, :2] for f in self.reference])
        b = np.array([f.poses[:, :2] for f in self.programs])
        return np.linalg.norm(a - b, axis=2)

    @staticmethod
    def arrival(frames: Sequence[Frame]) -> int | None:
        """The first step at which the leader is within its tolerance of the goal."""
        return next((f.step for f in frames if f.arrived), None)


def run_in_the_loop(
    scenario: Scenario,
    build: Path,
    *,
    follower_policy: str = "follower",
    leader_policy: str = "leader",
    wait: float = 30.0,
    firmware_speeds: bool = False,
    intruder: Callable[[Sequence[int], threading.Event], None] | None = None,
) -> LoopComparison:
    """Build the programs, run ``scenario`` with one per robot through the bridge, and the same scenario
    with the Python DDPG controllers; each program's log is ``build/logs/<robot>.csv``. With
    ``firmware_speeds`` the bridge rounds the programs' wheel speeds as the robot's firmware does.
    ``intruder``, when given, runs in a thread beside the programs with their radio ports and an event
    set when the run is over: a test sends hostile radio traffic through it."""
    check_portable(scenario)
    scenario = ddpg_scenario(scenario, follower_policy, leader_policy)
    follower_program = build_program(follower_policy, build / "follower")
    leader_program = (
        build_program(leader_policy, build / "leader") if scenario.formation.cooperative else follower_program
    )
    logs = output_folder(build / "logs")
    bridge = SimulatorBridge(bridge_scenario(scenario), port=0, wait=wait, firmware_speeds=firmware_speeds)
    outcome: dict[str, object] = {}

    def serve() -> None:
        try:
            outcome["frames"] = bridge.run()
        except BridgeError as error:
            outcome["error"] = error

    server = threading.Thread(target=serve, name="sil-bridge", daemon=True)
    server.start()
    ports = _free_udp_ports(len(scenario.robots))
    commands = program_commands(scenario, leader_program, follower_program, bridge.port, ports, logs)
    processes = [subprocess.Popen(c, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True) for c in commands]
    finished = threading.Event()
    if intruder is not None:
        threading.Thread(target=intruder, args=(ports, finished), name="sil-intruder", daemon=True).start()
    try:
        server.join(wait + scenario.steps * 0.05 + 60)
        if server.is_alive():
            raise BridgeError("the bridge did not finish in time")
        statuses = [p.wait(timeout=30) for p in processes]
    finally:
        finished.set()
        for process in processes:
            if process.poll() is None:
                process.kill()
                process.wait()
        bridge.close()
    if "error" in outcome:
        raise outcome["error"]  # type: ignore[misc]
    failed = [
        (c[4], s, (p.stderr.read() if p.stderr else ""))
        for c, s, p in zip(commands, statuses, processes, strict=True)
        if s
    ]
    if failed:
        raise BridgeError(
            f"program for {failed[0][0]} exited with {failed[0][1]}: {' '.join(failed[0][2].split())[:300]}"
        )
    reference = run_scenario(scenario).frames
    return LoopComparison(reference, outcome["frames"])  # type: ignore[arg-type]
