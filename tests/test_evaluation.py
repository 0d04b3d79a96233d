"""The evaluation suite: seeded layouts that make sense, stall detection, the CLI's files and table."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import pytest

from khepera_lab.cli import main
from khepera_lab.experiments.evaluation import STALL_DISTANCE, STALL_WINDOW, count_stalls, run_layout
from khepera_lab.experiments.layouts import ROBOT_CLEARANCE, SLOT_TOLERANCE, SuiteConfig, generate_layout
from khepera_lab.rl.train import validation_layout
from khepera_lab.sim.formation import shape_slots, slot_position
from khepera_lab.sim.simulation import Simulation

from .helpers import scenario


def test_layouts_depend_only_on_seed_and_index() -> None:
    small, large = SuiteConfig(seed=5, layouts=3), SuiteConfig(seed=5, layouts=30)
    assert generate_layout(5, 2, small) == generate_layout(5, 2, large)
    assert generate_layout(5, 2, small) != generate_layout(6, 2, small)


@pytest.mark.parametrize("index", range(40))
def test_every_layout_is_one_a_formation_could_complete(index: int) -> None:
    layout = generate_layout(2025, index)
    followers = len(layout.robots) - 1
    assert 2 <= followers <= 4 and len(layout.obstacles) <= 4
    starts = [(r.x, r.y) for r in layout.robots]
    assert all(
        math.dist(a, b) >= ROBOT_CLEARANCE for k, a in enumerate(starts) for b in starts[k + 1 :]
    )
    goal = (layout.target.x, layout.target.y)
    heading = math.atan2(goal[1] - starts[0][1], goal[0] - starts[0][0])
    slots = shape_slots(layout.formation.shape, layout.formation.spacing, followers)
    finals = [slot_position(*goal, heading, slot) for slot in slots]
    half_w, half_h = layout.arena.width / 2, layout.arena.height / 2
    for x, y in finals:  # every slot at the goal is inside the arena, with room for a robot
        assert abs(x) < half_w - 0.07 and abs(y) < half_h - 0.07
    for obstacle in layout.obstacles:
        for point in [*starts, goal, *finals]:
            assert math.dist((obstacle.x, obstacle.y), point) > obstacle.reach + 0.07
    assert layout.duration >= 60 + 3 * math.dist(starts[0], goal) / 0.05 - 1


def test_the_suite_has_obstacles_across_lanes_and_slots_near_walls() -> None:
    layouts = [generate_layout(2025, k) for k in range(50)]
    assert {len(layout.robots) - 1 for layout in layouts} == {2, 3, 4}
    assert {layout.formation.shape for layout in layouts} == {"wedge", "line", "column"}
    assert {len(layout.obstacles) for layout in layouts} == {0, 1, 2, 3, 4}
    assert sum(any(o.kind == "box" for o in layout.obstacles) for layout in layouts) > 5


def _standing(controller: dict, cooperative: bool = False, robots: list | None = None) -> list:
    sim = Simulation(
        scenario(
            robots=robots or [{"name": "r", "role": "leader", "x": 0.0, "y": 0.0}],
            target={"x": 1.0, "y": 0.0},
            controllers={"leader": controller, "follower": {"type": "villela", "stop_radius": 0.005}},
            formation={"shape": "line", "spacing": 0.5, "cooperative": cooperative},
            duration=STALL_WINDOW + 2.0,
        )
    )
    return sim.run()


def test_a_robot_that_stands_still_away_from_its_target_is_stalled() -> None:
    frames = _standing({"type": "constant", "v_left": 0.0, "v_right": 0.0})
    assert count_stalls(frames) == (("r",), 0)
    spinning = _standing({"type": "constant", "v_left": -0.05, "v_right": 0.05})  # turning in place
    assert count_stalls(spinning)[0] == ("r",)
    moving = _standing({"type": "constant", "v_left": 0.02, "v_right": 0.02})
    assert count_stalls(moving) == ((), 0)


def test_a_cooperative_leader_waiting_for_followers_that_close_in_is_not_stalled() -> None:
    robots = [
        {"name": "leader", "role": "leader", "x": 0.0, "y": 0.0},
        {"name": "f", "role": "follower", "x": -1.0, "y": 0.9, "theta": 0.0},
    ]
    frames = _standing({"type": "constant", "v_left": 0.0, "v_right": 0.0}, cooperative=True, robots=robots)
    assert frames[-1].d_s < frames[0].d_s - 0.1  # the follower closes in on its slot
    stalled, waits = count_stalls(frames)
    assert "leader" not in stalled and waits == 1


def test_run_layout_reports_every_figure() -> None:
    layout = generate_layout(2025, 7)
    run = run_layout(layout, 7, "villela", cooperative=False)
    assert run.arrived and run.arrival_time is not None
    assert len(run.follower_iae) == len(layout.robots) - 1
    assert run.total_iae == pytest.approx(run.leader_iae + sum(run.follower_iae))
    assert run.d_s_max >= run.d_s_mean > 0


def test_evaluate_writes_its_table_files_and_repeats_exactly(tmp_path: Path, capsys) -> None:
    outs = [tmp_path / "a", tmp_path / "b"]
    for out in outs:
        argv = ["evaluate", "--layouts", "2", "--sets", "villela", "--modes", "off", "--out", str(out)]
        code = main([*argv, "--no-progress"])
        assert code == 0
    printed = capsys.readouterr().out
    assert "| villela | off | 2 | " in printed
    first, second = ((out / "runs.csv").read_text() for out in outs)
    assert first == second
    rows = list(csv.DictReader(first.splitlines()))
    assert [r["layout"] for r in rows] == ["0", "1"]
    summary = json.loads((outs[0] / "summary.json").read_text())
    assert summary["suite"]["layouts"] == 2 and summary["summary"][0]["controllers"] == "villela"
    assert summary["suite"]["slot_tolerance"] == SLOT_TOLERANCE and summary["suite"]["reversal_hold"] > 0
    assert summary["suite"]["formation_frame"] == "route"
    assert (outs[0] / "evaluation.png").read_bytes()[:4] == b"\x89PNG"


def test_the_suite_waits_for_a_follower_until_it_is_where_the_suite_counts_it_arrived() -> None:
    assert SLOT_TOLERANCE == STALL_DISTANCE
    assert generate_layout(2025, 0).formation.slot_tolerance == SLOT_TOLERANCE
    assert generate_layout(2025, 0, SuiteConfig(slot_tolerance=0.0)).formation.slot_tolerance == 0.0
    assert validation_layout(0).formation.slot_tolerance == 0.0  # the recipe is chosen as it was trained
    sim = Simulation(generate_layout(2025, 1))  # the guard gets it: d_s_seen leaves out what is within it
    assert sim.wait_guard.tolerance == SLOT_TOLERANCE


@pytest.mark.parametrize(
    ("option", "value"),
    [(o, v) for o, values in (("--slot-tolerance", ("-0.01", "nan", "2", "near")),
                              ("--reversal-hold", ("-0.1", "nan", "9", "soon")),
                              ("--formation-frame", ("sideways", "", "ROUTE"))) for v in values],
)
def test_a_hostile_suite_option_gets_one_line(option: str, value: str, capsys: pytest.CaptureFixture) -> None:
    with pytest.raises(SystemExit) as stopped:
        main(["evaluate", "--layouts", "1", option, value])
    assert stopped.value.code == 2
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and option in error and "Traceback" not in error


def test_evaluate_takes_a_controller_set_file(tmp_path: Path, capsys) -> None:
    mine = tmp_path / "mine.yaml"
    mine.write_text(
        "name: slow_villela\nleader: {type: villela, v_max: 0.03}\nfollower: {type: villela, v_max: 0.03}\n"
    )
    code = main(
        ["evaluate", "--layouts", "1", "--sets", "villela", "--set-file", str(mine), "--modes", "off",
         "--out", str(tmp_path / "out"), "--no-progress"]
    )
    assert code == 0
    assert "| slow_villela | off | 1 |" in capsys.readouterr().out
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\nleader: {type: villela, v_max: -1}\nfollower: {type: villela}\n")
    assert main(["evaluate", "--layouts", "1", "--set-file", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "leader.villela.v_max" in capsys.readouterr().err
