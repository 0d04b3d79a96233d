"""The batched world's throughput on one core, beside our single world and VMAS (issue 23).

What one env-step is here: one world of the evaluation suite's 3-robot layouts (an arena, 1-6 boxes and
cylinders, three Khepera IV with 8 IR rays each) advances one control period: the IR rays cast and read
through the Webots table, d, e, d_s and the paper's rewards, the commanded wheels through the additive
avoidance layer and the saturation, the move with contacts resolved (``BatchedSimulation.step``). The
controllers are outside it (random wheel commands), as an environment's agents are.

Beside it, in the same process:

* **our single world**: one ``Simulation`` of the same layouts (pymunk, the same pipeline, wheels set
  from outside), env-steps/s = its control steps/s;
* **VMAS** (when ``vmas`` is installed, ``pip install vmas==1.5.2``): its ``navigation`` scenario with 3
  agents and 8 lidar rays on the CPU, random actions, at the same N (``torch.set_num_threads(1)``).

Memory per world: the batch's arrays (its state), plus the peak of what one step allocates (tracemalloc),
over N. One core: numpy's and torch's thread pools are set to 1 before they are imported.

Run: ``.venv/bin/python benchmarks/batched.py [--sizes 1 64 1024 4096] [--seconds 3] [--json FILE]``.
"""

from __future__ import annotations

import os

for _variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_variable] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402
import tracemalloc  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from khepera_lab.controllers.base import ExternalWheels  # noqa: E402
from khepera_lab.experiments.layouts import generate_layout  # noqa: E402
from khepera_lab.model.scenario import RobotFault, Scenario  # noqa: E402
from khepera_lab.sim.batch import BatchedSimulation, batch_ready  # noqa: E402
from khepera_lab.sim.simulation import Simulation  # noqa: E402

SUITE_SEED = 2025


def layouts(count: int = 50) -> list[Scenario]:
    """The suite's first ``count`` 3-robot layouts, without the shield and the fallback (which the
    batch leaves out)."""
    found = []
    index = 0
    while len(found) < count:
        layout = generate_layout(SUITE_SEED, index)
        index += 1
        if len(layout.robots) != 3:
            continue
        found.append(batch_ready(layout))
    return found


def _timed(step, seconds: float, least: int = 3) -> tuple[int, float]:
    """Call ``step`` until ``seconds`` passed (at least ``least`` times); returns (calls, wall seconds)."""
    calls, started = 0, time.perf_counter()
    while calls < least or time.perf_counter() - started < seconds:
        step()
        calls += 1
    return calls, time.perf_counter() - started


def batched(size: int, pool: list[Scenario], seconds: float) -> dict[str, float]:
    """Env-steps/s and bytes per world of ``size`` worlds (the pool's layouts, cycled)."""
    scenarios = [pool[k % len(pool)] for k in range(size)]
    tracemalloc.start()  # what building the batch keeps: its arrays and its per-world Python objects
    simulation = BatchedSimulation(scenarios)
    built, _ = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    rng = np.random.default_rng(0)
    commands = [rng.uniform(-0.1, 0.1, size=(size, 3, 2)) for _ in range(16)]
    counter = iter(range(10**12))

    def step() -> None:
        simulation.step(commands[next(counter) % 16])

    for _ in range(3):
        step()
    tracemalloc.start()
    step()
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    state = built + (simulation._previous_d.nbytes if simulation._previous_d is not None else 0)
    calls, wall = _timed(step, seconds)
    return {
        "env_steps_per_s": round(size * calls / wall, 1),
        "state_bytes_per_world": round(state / size, 1),
        "step_peak_bytes_per_world": round(peak / size, 1),
    }


def cooperative_with_faults(pool: list[Scenario]) -> list[Scenario]:
    """The pool made cooperative (the wait guard runs) with a follower whose motors stop at 5 s and a
    worn wheel on the other at 8 s in every layout: the batch's guard and robot-fault paths."""
    changed = []
    for layout in pool:
        names = [r.name for r in layout.robots]
        faults = layout.faults.model_copy(update={"robot_faults": [
            RobotFault(robot=names[1], kind="stop", at=5.0),
            RobotFault(robot=names[2], kind="wheel", at=8.0, wheel="left", factor=0.3),
        ]})
        formation = layout.formation.model_copy(update={"cooperative": True})
        changed.append(layout.model_copy(update={"faults": faults, "formation": formation}))
    return changed


def single_world(pool: list[Scenario], seconds: float) -> float:
    """Control steps/s of one pymunk Simulation of the pool's layouts (wheels set from outside)."""
    rng = np.random.default_rng(0)
    steps = wall = 0.0
    for layout in pool[:5]:
        simulation = Simulation(layout)
        agents = [ExternalWheels() for _ in layout.robots]
        for index, agent in enumerate(agents):
            simulation.install_controller(index, agent)

        def step(simulation: Simulation = simulation, agents: list[ExternalWheels] = agents) -> None:
            for agent in agents:
                agent.action = tuple(rng.uniform(-0.1, 0.1, 2))
            simulation.step()

        calls, spent = _timed(step, seconds / 5)
        steps += calls
        wall += spent
    return round(steps / wall, 1)


def vmas_navigation(size: int, seconds: float) -> float | None:
    """VMAS ``navigation`` (3 agents, 8 lidar rays, CPU) env-steps/s at ``size`` worlds; None without vmas."""
    try:
        import torch
        import vmas
    except ImportError:
        return None
    torch.set_num_threads(1)
    env = vmas.make_env(
        scenario="navigation", num_envs=size, device="cpu", continuous_actions=True, seed=0,
        n_agents=3, n_lidar_rays=8,
    )
    env.reset()
    generator = torch.Generator().manual_seed(0)
    actions = [[torch.rand((size, 2), generator=generator) * 2 - 1 for _ in range(3)] for _ in range(16)]
    counter = iter(range(10**12))

    def step() -> None:
        env.step(actions[next(counter) % 16])

    for _ in range(3):
        step()
    calls, wall = _timed(step, seconds)
    return round(size * calls / wall, 1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[1, 64, 1024, 4096])
    parser.add_argument("--seconds", type=float, default=3.0, help="wall time per measurement")
    parser.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = parser.parse_args()
    if any(not 1 <= n <= 65_536 for n in args.sizes) or not 0.1 <= args.seconds <= 600:
        parser.error("--sizes must be 1..65536 and --seconds 0.1..600")
    pool = layouts()
    single = single_world(pool, args.seconds)
    rows = []
    print(f"our single world (pymunk Simulation, 3 robots): {single:,.0f} env-steps/s")
    print(f"{'N':>6} {'batched env-steps/s':>20} {'× single':>9} {'VMAS env-steps/s':>17} {'× VMAS':>7} "
          f"{'state B/world':>14} {'step peak B/world':>18}")
    for size in args.sizes:
        ours = batched(size, pool, args.seconds)
        theirs = vmas_navigation(size, args.seconds)
        row = {"worlds": size, **ours, "vmas_env_steps_per_s": theirs,
               "times_single_world": round(ours["env_steps_per_s"] / single, 2),
               "times_vmas": round(ours["env_steps_per_s"] / theirs, 2) if theirs else None}
        rows.append(row)
        vmas_text = f"{theirs:,.0f}" if theirs else "-"
        ratio = f"{row['times_vmas']:.2f}" if theirs else "-"
        print(f"{size:>6} {ours['env_steps_per_s']:>20,.0f} {row['times_single_world']:>9.1f} {vmas_text:>17} "
              f"{ratio:>7} {ours['state_bytes_per_world']:>14,.0f} {ours['step_peak_bytes_per_world']:>18,.0f}")
    largest = max(args.sizes)
    guarded = batched(largest, cooperative_with_faults(pool), args.seconds)
    plain = next(row for row in rows if row["worlds"] == largest)
    guarded["times_fault_free"] = round(guarded["env_steps_per_s"] / plain["env_steps_per_s"], 2)
    guarded["worlds"] = largest
    print(f"{largest:>6} cooperative (the wait guard), a follower stopped and a wheel worn in every world: "
          f"{guarded['env_steps_per_s']:,.0f} env-steps/s (x{guarded['times_fault_free']:.2f} of fault-free), "
          f"{guarded['state_bytes_per_world']:,.0f} + {guarded['step_peak_bytes_per_world']:,.0f} B/world")
    if args.json is not None:
        result = {"single_world_env_steps_per_s": single, "rows": rows, "cooperative_with_faults": guarded,
                  "seconds": args.seconds,
                  "machine": f"{platform.machine()} {platform.processor() or platform.system()}",
                  "cores": os.cpu_count()}
        args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
