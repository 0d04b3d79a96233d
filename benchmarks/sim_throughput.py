"""Simulation throughput: control steps per second and µs per step by stage, against a measured floor.

For N = 3 (the built-in ``obstacles`` scenario), 10, 30 and 100 robots (a wedge among cylinders), this
runs the real Simulation with a bounded Recorder and prints, per step:
physics (world.step), sensing (poses + IR + noise), control (errors, rewards, controllers, Braitenberg),
recording (Frame assembly + Recorder.append), the total, and steps/s.

Beside each it measures, in the same process, the *floor*: the same pymunk space stepped bare (the same
substeps, no project code) plus 8·N rays through pymunk's public ``segment_query_first``, and prints the
ratio total/floor. Targets (issue 2): obstacles with 3 robots ≥ 6,000 steps/s and within 2× of the floor;
100 robots ≥ 250 steps/s.

Run: ``python benchmarks/sim_throughput.py [--seconds S]`` (one core is used; pin with ``taskset -c 0``).
"""

from __future__ import annotations

import argparse
import math
import platform
import time

import numpy as np
import pymunk

from khepera_lab.experiments.recorder import Recorder
from khepera_lab.model.scenario import Scenario, load_scenario
from khepera_lab.sim.simulation import Simulation


def crowd_scenario(robots: int) -> Scenario:
    """A cooperative wedge of ``robots`` robots heading +x through a field of cylinders."""
    spacing = 0.5
    depth = (robots // 2 + 1) * spacing
    width = max(6.0, 2 * depth + 4)
    leader_x = -width / 2 + depth + 1.0
    robots_config = [{"name": "leader", "role": "leader", "x": leader_x, "y": 0.0, "theta": 0.0}]
    for k in range(robots - 1):
        rank, side = k // 2 + 1, (1 if k % 2 == 0 else -1)
        offset = rank * spacing / math.sqrt(2)
        robots_config.append({"name": f"follower_{k + 1}", "role": "follower", "x": leader_x - offset - 0.05,
                              "y": side * offset + 0.03, "theta": 0.0})
    rng = np.random.default_rng(0)
    obstacles = [
        {"kind": "cylinder", "name": f"post_{i}", "x": float(x), "y": float(y), "radius": 0.06}
        for i, (x, y) in enumerate(rng.uniform([leader_x + 0.5, -depth], [width / 2 - 0.5, depth], (20, 2)))
    ]
    return Scenario.model_validate({
        "name": f"crowd_{robots}", "arena": {"width": width, "height": width}, "robots": robots_config,
        "formation": {"shape": "wedge", "spacing": spacing, "cooperative": True},
        "target": {"x": width / 2 - 0.3, "y": 0.0}, "obstacles": obstacles, "duration": 3600.0,
    })


def measure_simulation(scenario: Scenario, seconds: float) -> dict[str, float]:
    simulation = Simulation(scenario, profile=True)
    recorder = Recorder(max_frames=2000)
    for _ in range(20):  # warm up
        recorder.append(simulation.step())
    simulation.profile.__init__()  # zero the counters after the warm-up
    recording = 0.0
    started = time.perf_counter()
    steps = 0
    while time.perf_counter() - started < seconds:
        frame = simulation.step()
        before = time.perf_counter()
        recorder.append(frame)
        recording += time.perf_counter() - before
        steps += 1
    elapsed = time.perf_counter() - started
    profile = simulation.profile
    per_step = 1e6 / steps
    return {
        "steps_per_s": steps / elapsed,
        "total_us": elapsed * per_step,
        "physics_us": profile.physics * per_step,
        "sensing_us": profile.sensing * per_step,
        "control_us": profile.control * per_step,
        "recording_us": (profile.frame + recording) * per_step,
    }


def measure_floor(scenario: Scenario, seconds: float) -> float:
    """µs per control step of a bare pymunk space like the simulation's plus 8·N public ray queries."""
    simulation = Simulation(scenario)
    space: pymunk.Space = simulation.world.space
    bodies = [r.body for r in simulation.world._robots]
    for body in bodies:
        body.velocity = (0.05 * math.cos(body.angle), 0.05 * math.sin(body.angle))
    robot = scenario.robot
    directions = [(math.cos(a), math.sin(a)) for a in robot.ir_angles_rad]
    filters = [r.shape.filter for r in simulation.world._robots]
    dt = scenario.control_period / scenario.substeps
    mount, reach = robot.ir_mount_radius, robot.ir_mount_radius + robot.ir_range
    steps = 0
    started = time.perf_counter()
    while time.perf_counter() - started < seconds:
        for _ in range(scenario.substeps):
            space.step(dt)
        for body, shape_filter in zip(bodies, filters, strict=True):
            x, y = body.position
            for dx, dy in directions:
                space.segment_query_first((x + mount * dx, y + mount * dy), (x + reach * dx, y + reach * dy),
                                          0.0, shape_filter)
        steps += 1
    return (time.perf_counter() - started) / steps * 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=3.0, help="measuring time per configuration")
    args = parser.parse_args()
    print(f"python {platform.python_version()}, pymunk {pymunk.version}, numpy {np.__version__}, "
          f"{platform.processor() or platform.machine()}")
    header = (f"{'robots':>6} {'scenario':<10} {'steps/s':>8} {'x real':>7} {'total':>8} {'physics':>8} "
              f"{'sensing':>8} {'control':>8} {'record':>8} {'floor':>8} {'ratio':>6}")
    print(header + "\n" + "-" * len(header) + "   (µs per control step)")
    for robots in (3, 10, 30, 100):
        scenario = load_scenario("obstacles") if robots == 3 else crowd_scenario(robots)
        result = measure_simulation(scenario, args.seconds)
        floor = measure_floor(scenario, args.seconds)
        realtime = result["steps_per_s"] * scenario.control_period
        print(f"{robots:6d} {scenario.name:<10} {result['steps_per_s']:8.0f} {realtime:7.0f} "
              f"{result['total_us']:8.1f} {result['physics_us']:8.1f} {result['sensing_us']:8.1f} "
              f"{result['control_us']:8.1f} {result['recording_us']:8.1f} {floor:8.1f} "
              f"{result['total_us'] / floor:6.2f}")
    print("targets: 3 robots >= 6000 steps/s and ratio <= 2; 100 robots >= 250 steps/s")


if __name__ == "__main__":
    main()
