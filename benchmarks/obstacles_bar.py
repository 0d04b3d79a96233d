"""Can the `obstacles` bar of issue 18 be met, and by which followers? A leader-law grid.

The bar (`compare obstacles`, cooperative): the leader's ISE at most 1.15 × the straight-line limit
(52.2 at 0.1 m/s, so 60.0) and below Villela's, *and* each follower's IAE below Villela's. The leader
can only be that fast if its followers keep up with a slot that moves at the wheel limit; how much it
may wait for them is the trade-off. This script measures it directly: the paper's eq. 6 as the leader
(v = min(v_max, K_p·d − K_f·d_s), at v_max 0.1 m/s, K_r 0.05 m, ω_max π/2), over a grid of K_f, behind

* Villela's follower law at the wheel limit (v_max 0.1 m/s, ω_max π/2, the scenario's 5 mm stop radius):
  what a follower that drives as fast as the robot can achieves;
* each DDPG follower given (default: the shipped one), with its forward speed at d = 0.3 m straight
  ahead, nothing in sight (:func:`cruise_speed`).

Two reference rows: the scenario's Villela pair (the bar's "Villela's") and the shipped DDPG pair.
A row *meets* the bar when all three lines hold. Deterministic (the scenario's seed); one run per row.

Run: ``.venv/bin/python benchmarks/obstacles_bar.py [--follower POLICY ...]``. Writes
``benchmarks/results/obstacles_bar.json`` and prints a table.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from khepera_lab.controllers.ddpg import load_policy
from khepera_lab.controllers.sets import ControllerSet
from khepera_lab.experiments.runs import run_scenario, with_overrides
from khepera_lab.model.scenario import DDPGControllerConfig, VillelaControllerConfig, load_scenario

ISE_BAR = 1.15 * 52.2
WHEEL_LIMIT = 0.1
GAINS = (0.0, 0.4, 0.8, 1.6, 2.4, 3.2, 4.8)


def fast_leader(k_f: float) -> VillelaControllerConfig:
    """Eq. 6 at the wheel limit: the leader the bar's ISE allows, waiting with gain ``k_f``."""
    return VillelaControllerConfig(v_max=WHEEL_LIMIT, k_r=0.05, omega_max=math.pi / 2, k_f=k_f)


def cruise_speed(policy: str) -> float:
    """A follower policy's forward speed (m/s, the wheels' mean) 0.3 m straight behind its slot with
    nothing in sight: how fast it closes on a slot that runs away at the wheel limit."""
    actor = load_policy(policy)
    values = {"e": 0.0, "d": 0.3, "d_fine": 0.1, **{f"ir_{k}": 0.2 for k in range(8)}}
    return float(np.mean(actor(np.array([values[name] for name in actor.observation_names]))))


def measure(name: str, controllers: ControllerSet | str, k_f: float | None = None) -> dict:
    """One cooperative `obstacles` run: the leader's ISE, each follower's IAE, arrival, collisions."""
    scenario = with_overrides(load_scenario("obstacles"), cooperative=True, controller_set=controllers)
    metrics = run_scenario(scenario).metrics
    return {
        "followers": name,
        "k_f": k_f,
        "leader_ise": round(metrics.leader.ise, 2),
        "follower_iae": [round(robot.iae, 2) for robot in metrics.robots[1:]],
        "leader_arrival_s": None if metrics.leader_arrival_time is None else round(metrics.leader_arrival_time, 2),
        "collisions": metrics.collisions,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--follower", action="append", help="a DDPG follower policy (default: the shipped one)")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "obstacles_bar.json")
    args = parser.parse_args()
    followers = args.follower or ["follower"]

    villela = measure("Villela pair (the scenario's)", "villela")
    rows = [villela, measure("shipped DDPG pair", "ddpg")]
    wheel_limit_follower = VillelaControllerConfig(
        v_max=WHEEL_LIMIT, k_r=0.05, omega_max=math.pi / 2, stop_radius=0.005
    )
    for k_f in GAINS:
        controllers = ControllerSet(name="bar", leader=fast_leader(k_f), follower=wheel_limit_follower)
        rows.append(measure("Villela at the wheel limit", controllers, k_f))
    cruise = {}
    for policy in followers:
        cruise[policy] = round(cruise_speed(policy), 4)
        follower = DDPGControllerConfig(policy=policy, cooperative_policy=None)
        for k_f in GAINS:
            controllers = ControllerSet(name="bar", leader=fast_leader(k_f), follower=follower)
            rows.append(measure(f"DDPG {policy}", controllers, k_f))

    for row in rows:
        row["meets"] = bool(
            row["leader_ise"] <= ISE_BAR
            and row["leader_ise"] < villela["leader_ise"]
            and all(ours < theirs for ours, theirs in zip(row["follower_iae"], villela["follower_iae"], strict=True))
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    report = {"ise_bar": ISE_BAR, "villela": villela, "cruise_speed_m_s": cruise, "rows": rows}
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"bar: leader ISE <= {ISE_BAR:.1f} and < {villela['leader_ise']}, follower IAE < {villela['follower_iae']}")
    print("DDPG cruise speeds (m/s, d = 0.3 m):", cruise)
    print("| followers | K_f | leader ISE | follower IAE | arrival (s) | collisions | meets |")
    print("|---|---:|---:|---|---:|---:|---|")
    for row in rows:
        k_f = "–" if row["k_f"] is None else row["k_f"]
        print(f"| {row['followers']} | {k_f} | {row['leader_ise']} | {row['follower_iae']} | "
              f"{row['leader_arrival_s']} | {row['collisions']} | {'yes' if row['meets'] else 'no'} |")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
