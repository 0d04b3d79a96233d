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

``--pairs DIR`` judges trained pairs instead (``DIR/seed*/follower`` and ``DIR/seed*/leader``, as
``benchmarks/seeds.py`` writes them): each on the `obstacles` bar and on the `formation` one of
``tests/test_rl_shipped.py`` (cooperative arrival ≥ 1.5 × and the followers' peak error ≤ 0.7 × the
non-cooperative run's, no collision, the wedge settled), so that the shipped pair's figures can be
read against every seed's.

Run: ``.venv/bin/python benchmarks/obstacles_bar.py [--follower POLICY ...]`` (writes
``benchmarks/results/obstacles_bar.json``) or ``... --pairs runs/seeds`` (writes
``benchmarks/results/scenario_bars_seeds.json``); prints a table.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from khepera_lab.controllers.ddpg import load_policy
from khepera_lab.controllers.sets import ControllerSet, ddpg_leader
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


FORMATION_ARRIVAL_BAR = 1.5
FORMATION_PEAK_BAR = 0.7


def measure_pair(seed_folder: Path, villela: dict) -> dict:
    """A trained pair (``seed_folder``/follower and /leader) on the `obstacles` and `formation` bars."""
    follower = str(seed_folder / "follower" / "policy.safetensors")
    controllers = ControllerSet(
        name="pair",
        leader=ddpg_leader(follower, str(seed_folder / "leader" / "policy.safetensors")),
        follower=DDPGControllerConfig(policy=follower, cooperative_policy=None),
    )
    row = measure(seed_folder.name, controllers)
    runs = {
        cooperative: run_scenario(
            with_overrides(load_scenario("formation"), cooperative=cooperative, controller_set=controllers)
        ).metrics
        for cooperative in (False, True)
    }
    alone, waiting = runs[False], runs[True]
    arrival = (
        None
        if alone.leader_arrival_time is None or waiting.leader_arrival_time is None
        else waiting.leader_arrival_time / alone.leader_arrival_time
    )
    peak = waiting.d_s_max / alone.d_s_max if alone.d_s_max > 0 else None
    row["meets"] = meets(row, villela)
    row["formation"] = {
        "arrival_ratio": None if arrival is None else round(arrival, 3),
        "peak_ratio": None if peak is None else round(peak, 3),
        "collisions": waiting.collisions,
        "settled": waiting.settle_time is not None,
    }
    row["formation_meets"] = bool(
        arrival is not None
        and arrival >= FORMATION_ARRIVAL_BAR
        and peak is not None
        and peak <= FORMATION_PEAK_BAR
        and waiting.collisions == 0
        and waiting.settle_time is not None
    )
    return row


def meets(row: dict, villela: dict) -> bool:
    """The `obstacles` bar: the leader's ISE within :data:`ISE_BAR` and below Villela's, each follower's
    IAE below Villela's."""
    return bool(
        row["leader_ise"] <= ISE_BAR
        and row["leader_ise"] < villela["leader_ise"]
        and all(ours < theirs for ours, theirs in zip(row["follower_iae"], villela["follower_iae"], strict=True))
    )


def judge_pairs(folder: Path, out: Path) -> None:
    """``--pairs``: every ``folder/seed*`` pair on both bars, a table and ``out``."""
    seeds = sorted(
        (path for path in folder.glob("seed*") if (path / "leader" / "policy.safetensors").is_file()),
        key=lambda path: int(path.name.removeprefix("seed")) if path.name[4:].isdigit() else 1 << 30,
    )
    if not seeds:
        raise SystemExit(f"--pairs {folder}: no seed*/follower and seed*/leader policies there")
    villela = measure("Villela pair (the scenario's)", "villela")
    rows = [measure_pair(path, villela) for path in seeds]
    out.parent.mkdir(parents=True, exist_ok=True)
    report = {"ise_bar": ISE_BAR, "villela": villela, "pairs": str(folder), "rows": rows,
              "formation_bars": {"arrival_ratio_min": FORMATION_ARRIVAL_BAR, "peak_ratio_max": FORMATION_PEAK_BAR}}
    out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"obstacles bar: leader ISE <= {ISE_BAR:.1f} and < {villela['leader_ise']}, "
          f"follower IAE < {villela['follower_iae']}; formation: arrival >= 1.5x, peak <= 0.7x")
    print("| pair | leader ISE | follower IAE | obstacles | formation arrival | formation peak | formation |")
    print("|---|---:|---|---|---:|---:|---|")
    for row in rows:
        form = row["formation"]
        print(f"| {row['followers']} | {row['leader_ise']} | {row['follower_iae']} | "
              f"{'meets' if row['meets'] else 'misses'} | {form['arrival_ratio']} | {form['peak_ratio']} | "
              f"{'meets' if row['formation_meets'] else 'misses'} |")
    print(f"wrote {out}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--follower", action="append", help="a DDPG follower policy (default: the shipped one)")
    parser.add_argument("--pairs", type=Path, help="judge the trained pairs DIR/seed*/{follower,leader} instead")
    parser.add_argument("--out", type=Path, help="the JSON written (default: results/obstacles_bar.json, "
                        "with --pairs results/scenario_bars_seeds.json)")
    args = parser.parse_args()
    results = Path(__file__).parent / "results"
    if args.pairs is not None:
        judge_pairs(args.pairs, args.out or results / "scenario_bars_seeds.json")
        return
    args.out = args.out or results / "obstacles_bar.json"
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
        row["meets"] = meets(row, villela)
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
