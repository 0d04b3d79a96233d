"""Scenario files: built-ins load, YAML/JSON round-trip, bad files get one clear message."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from khepera_lab.model.scenario import ScenarioError, builtin_names, load_scenario, save_scenario


def test_the_three_paper_scenarios_are_built_in() -> None:
    assert {"single", "formation", "obstacles"} <= set(builtin_names())
    formation = load_scenario("formation")
    assert [r.role for r in formation.robots] == ["leader", "follower", "follower"]
    assert formation.control_period == 0.05
    assert len(load_scenario("obstacles").obstacles) == 2
    assert len(load_scenario("single").robots) == 1


@pytest.mark.parametrize("name", ["single", "formation", "obstacles"])
@pytest.mark.parametrize("suffix", [".yaml", ".json"])
def test_scenarios_round_trip_through_files(name: str, suffix: str, tmp_path: Path) -> None:
    original = load_scenario(name)
    path = save_scenario(original, tmp_path / f"{name}{suffix}")
    loaded = load_scenario(path)
    assert loaded == original
    assert save_scenario(loaded, tmp_path / f"again{suffix}").read_text() == path.read_text()


BAD_FILES = {
    "not_yaml.yaml": ("robots: [\n  - {name: a", "not valid YAML"),
    "not_json.json": ('{"name": ', "not valid JSON"),
    "a_list.yaml": ("- 1\n- 2\n", "must be a mapping"),
    "wrong_type.yaml": (
        "name: x\nrobots: [{name: a, role: leader, x: abc, y: 0}]\ntarget: {x: 1, y: 0}\n",
        "robots.0.x",
    ),
    "unknown_field.yaml": (
        "name: x\nrobots: [{name: a, role: leader, x: 0, y: 0}]\ntarget: {x: 1, y: 0}\nspeed_of_light: 3\n",
        "speed_of_light",
    ),
    "missing_target.yaml": ("name: x\nrobots: [{name: a, role: leader, x: 0, y: 0}]\n", "target"),
    "no_leader.yaml": (
        "name: x\nrobots: [{name: a, role: follower, x: 0, y: 0}]\ntarget: {x: 1, y: 0}\n",
        "exactly one robot must have role 'leader'",
    ),
    "outside.yaml": (
        "name: x\nrobots: [{name: a, role: leader, x: 9, y: 0}]\ntarget: {x: 1, y: 0}\n",
        "robot 'a' at (9.0, 0.0) is outside the arena",
    ),
    "bad_obstacle.yaml": (
        "name: x\nrobots: [{name: a, role: leader, x: 0, y: 0}]\ntarget: {x: 1, y: 0}\n"
        "obstacles: [{kind: cylinder, name: c, x: 0.5, y: 0, radius: -1}]\n",
        "obstacles.0.cylinder.radius",
    ),
    "bad_controller.yaml": (
        "name: x\nrobots: [{name: a, role: leader, x: 0, y: 0}]\ntarget: {x: 1, y: 0}\n"
        "controllers: {leader: {type: pid}}\n",
        "controllers.leader",
    ),
    # Chipmunk aborts the process (SIGABRT) on an infinite mass; a subnormal one throws the robot out.
    "infinite_mass.yaml": (
        "name: x\nrobots: [{name: a, role: leader, x: 0, y: 0}]\ntarget: {x: 1, y: 0}\nrobot: {mass: .inf}\n",
        "robot.mass",
    ),
    "subnormal_mass.yaml": (
        "name: x\nrobots: [{name: a, role: leader, x: 0, y: 0}]\ntarget: {x: 1, y: 0}\nrobot: {mass: 5.0e-324}\n",
        "robot.mass",
    ),
    "huge_wheels.yaml": (
        "name: x\nrobots: [{name: a, role: leader, x: 0, y: 0}]\ntarget: {x: 1, y: 0}\n"
        "robot: {wheel_radius: 1.0e+308}\n",
        "robot.wheel_radius",
    ),
    "bad_period.yaml": (
        "name: x\nrobots: [{name: a, role: leader, x: 0, y: 0}]\ntarget: {x: 1, y: 0}\ncontrol_period: 0\n",
        "control_period",
    ),
}


@pytest.mark.parametrize("filename", sorted(BAD_FILES))
def test_bad_files_get_one_clear_message_naming_the_problem(filename: str, tmp_path: Path) -> None:
    text, expected = BAD_FILES[filename]
    path = tmp_path / filename
    path.write_text(text)
    with pytest.raises(ScenarioError) as caught:
        load_scenario(path)
    message = str(caught.value)
    assert expected in message
    assert str(path) in message
    assert "\n" not in message


def test_a_missing_file_names_the_built_ins() -> None:
    with pytest.raises(ScenarioError, match=r"no such scenario file.*formation"):
        load_scenario("no/such/file.yaml")


def test_the_cli_reports_a_bad_file_in_one_line_without_a_traceback(tmp_path: Path) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text(BAD_FILES["wrong_type.yaml"][0])
    done = subprocess.run(
        [sys.executable, "-m", "khepera_lab.cli", "run", str(path), "--out", str(tmp_path / "out")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 2
    assert "robots.0.x" in done.stderr
    assert "Traceback" not in done.stderr
    assert not (tmp_path / "out").exists()


def test_saving_to_an_unknown_suffix_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match=r"\.yaml, \.yml or \.json"):
        save_scenario(load_scenario("single"), tmp_path / "scenario.txt")


def test_a_scenario_with_too_many_obstacles_is_refused_by_count_before_each_is_validated() -> None:
    import yaml

    from khepera_lab.model.scenario import ScenarioError, load_scenario, scenario_from_text

    data = load_scenario("formation").model_dump(mode="json")
    cylinder = {"kind": "cylinder", "x": 0.0, "y": 0.0, "radius": 0.05}
    data["obstacles"] = [{**cylinder, "name": f"o{i}"} for i in range(10_000)]
    with pytest.raises(ScenarioError, match=r"obstacles: 10000 given, at most 500"):
        scenario_from_text(yaml.safe_dump(data), "many.yaml")
