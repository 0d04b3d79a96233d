"""Property-based fuzzing of what comes from outside: scenario files and command-line options.

Every case must end in one of two outcome classes: a clean one-line error (exit status 2, one line on
stderr, no traceback), or a run whose every output is finite. ``FUZZ_CASES`` cases run by default; the
slow run (``make test-all``) runs ``FUZZ_CASES_SLOW``.
"""

from __future__ import annotations

import copy
import json
import math
import os
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from khepera_lab.cli import main
from khepera_lab.model.scenario import builtin_names, load_scenario

FUZZ_CASES = int(os.environ.get("KHEPERA_FUZZ_CASES", "1000"))
FUZZ_CASES_SLOW = int(os.environ.get("KHEPERA_FUZZ_CASES_SLOW", "1500"))

HOSTILE_NUMBERS = [
    math.nan,
    math.inf,
    -math.inf,
    1e308,
    -1e308,
    5e-324,
    0.0,
    -0.0,
    -1.0,
    1e-9,
    1e9,
    2**64,
    -(2**63),
]
HOSTILE_VALUES = [
    None,
    True,
    "",
    "abc",
    "../../etc/passwd",
    "a\nb",
    "x" * 5000,
    [],
    {},
    [1, 2, 3],
    {"nested": {"deeper": [1, {"x": 1}]}},
]


def scalar() -> st.SearchStrategy:
    """One hostile value, always a fresh copy: later mutations of a case must not reach the shared samples
    (they would change what the next case draws, which Hypothesis rightly calls flaky)."""
    return st.one_of(
        st.sampled_from(HOSTILE_NUMBERS + HOSTILE_VALUES),
        st.floats(allow_nan=True, allow_infinity=True),
        st.integers(min_value=-(2**70), max_value=2**70),
        st.text(max_size=40),
    ).map(copy.deepcopy)


def paths_of(data: object, prefix: tuple = ()) -> list[tuple]:
    """Every path to a value inside nested dicts and lists."""
    found = [prefix] if prefix else []
    if isinstance(data, dict):
        for key, value in data.items():
            found += paths_of(value, (*prefix, key))
    elif isinstance(data, list):
        for index, value in enumerate(data):
            found += paths_of(value, (*prefix, index))
    return found


def set_path(data: object, path: tuple, value: object) -> None:
    for part in path[:-1]:
        data = data[part]  # type: ignore[index]
    data[path[-1]] = value  # type: ignore[index]


BASES = {name: load_scenario(name).model_dump(mode="json") for name in builtin_names()}


@st.composite
def hostile_scenario(draw: st.DrawFn) -> object:
    """A built-in scenario with 1-4 values replaced by hostile ones, keys added, or lists stretched."""
    data = json.loads(json.dumps(BASES[draw(st.sampled_from(sorted(BASES)))]))
    data["duration"] = draw(st.sampled_from([0.5, 1.0, 2.0]))
    for _ in range(draw(st.integers(1, 4))):
        paths = paths_of(data)
        path = draw(st.sampled_from(paths))
        action = draw(st.sampled_from(["value", "value", "value", "key", "grow", "drop"]))
        if action == "value":
            set_path(data, path, draw(scalar()))
        elif action == "key":
            target = data
            for part in path[:-1]:
                target = target[part]
            if isinstance(target, dict):
                target[draw(st.text(max_size=12))] = draw(scalar())
        elif action == "grow":
            value = draw(scalar())
            set_path(data, path, [copy.deepcopy(value) for _ in range(draw(st.sampled_from([2, 9, 300])))])
        elif isinstance(data, dict) and len(path) == 1:
            data.pop(path[0], None)
    return data


OUTCOMES: Counter[str] = Counter()
"""Outcome classes of every fuzz case of this module, printed at its end (run with -s to see them)."""


@pytest.fixture(scope="module", autouse=True)
def _report_outcomes() -> Iterator[None]:
    yield
    print(f"\nfuzz outcomes: {dict(OUTCOMES)}")


def check_outcome(code: int, out: Path, captured: pytest.CaptureFixture) -> str:
    err = captured.readouterr().err
    if code == 2:
        lines = [line for line in err.splitlines() if line.strip()]
        assert len(lines) == 1, err
        assert "Traceback" not in err and "error:" in lines[0]
        OUTCOMES["one-line error"] += 1
        return "error"
    assert code == 0, f"exit {code}: {err}"
    metrics = json.loads((out / "metrics.json").read_text(), parse_constant=_no_constants)
    assert all(math.isfinite(v) for v in _numbers(metrics))
    rows = (out / "trajectory.csv").read_text().splitlines()
    for row in rows[1:]:
        for cell in row.split(","):
            assert cell.lower() not in ("nan", "inf", "-inf"), row
    OUTCOMES["finite run"] += 1
    return "ran"


def _no_constants(name: str) -> float:
    raise AssertionError(f"metrics.json holds {name}")


def _numbers(data: object) -> list[float]:
    if isinstance(data, bool):
        return []
    if isinstance(data, int | float):
        return [float(data)]
    if isinstance(data, dict):
        return [v for value in data.values() for v in _numbers(value)]
    if isinstance(data, list):
        return [v for value in data for v in _numbers(value)]
    return []


def _run_case(data: object, tmp_path: Path, capsys: pytest.CaptureFixture, as_json: bool) -> None:
    path = tmp_path / ("case.json" if as_json else "case.yaml")
    try:
        text = json.dumps(data, allow_nan=True) if as_json else yaml.safe_dump(data, allow_unicode=True)
    except (ValueError, OverflowError):
        return
    path.write_text(text)
    out = tmp_path / "out"
    code = main(["run", str(path), "--out", str(out)])
    check_outcome(code, out, capsys)


def _fuzz(cases: int):
    return settings(
        max_examples=cases,
        deadline=None,
        suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
        derandomize=True,
        database=None,
    )


@_fuzz(FUZZ_CASES)
@given(data=hostile_scenario(), as_json=st.booleans())
def test_hostile_scenario_files_end_in_a_one_line_error_or_a_finite_run(
    data: object, as_json: bool, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    _run_case(data, tmp_path, capsys, as_json)


@pytest.mark.slow
@_fuzz(FUZZ_CASES_SLOW)
@given(data=hostile_scenario(), as_json=st.booleans())
def test_many_more_hostile_scenario_files(
    data: object, as_json: bool, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    _run_case(data, tmp_path, capsys, as_json)


OPTION_VALUES = st.one_of(
    st.sampled_from(["nan", "inf", "-1", "0", "1e308", "9" * 5000, "", "abc", "\n", "-0", "0.0001", "70000"]),
    st.integers(-(10**6), 10**6).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(str),
    st.text(max_size=20),
)
COMMANDS = {
    "run": (["run", "single"], ["--duration", "--seed", "--out", "--controllers"]),
    "compare": (["compare", "single"], ["--duration", "--sets", "--modes"]),
    "surface": (["surface", "villela"], ["--wheel-limit", "--d-max", "--d-s", "--resolution"]),
    "evaluate": (["evaluate", "--no-progress"], ["--layouts", "--seed", "--sets", "--modes"]),
    "train": (["train", "follower", "--no-progress"], ["--steps", "--seed", "--eval-episodes"]),
}


@_fuzz(max(200, FUZZ_CASES // 4))
@given(
    command=st.sampled_from(sorted(COMMANDS)),
    options=st.lists(st.tuples(st.integers(0, 10), OPTION_VALUES), min_size=1, max_size=3),
)
def test_hostile_command_line_options_are_refused_in_one_line(
    command: str, options: list, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    base, names = COMMANDS[command]
    argv = list(base)
    for which, value in options:
        name = names[which % len(names)]
        argv += [name, value] + ([value] if name == "--resolution" else [])
    if command == "surface":
        argv += ["--out", str(tmp_path / "s.csv")]
    # Only refusals are exercised here: a valid combination is skipped rather than run at length.
    from khepera_lab.cli import build_parser

    try:
        args = build_parser().parse_args(argv)
    except SystemExit as stop:
        err = capsys.readouterr().err
        assert stop.code == 2
        assert len([line for line in err.splitlines() if line.strip()]) == 1, err
        return
    assert args.command == command


# ------------------------------------------------------------------------------- lab commands
def _command(draw: st.DrawFn, names: list[str]) -> object:
    from khepera_lab.model.scenario import BoxObstacle, CylinderObstacle, VillelaControllerConfig
    from khepera_lab.sim import commands

    number = draw(st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([0.0, 1.0, -1.9, 5e300])))
    name = draw(st.one_of(st.sampled_from(names), st.text(max_size=10)))
    kind = draw(st.integers(0, 7))
    if kind == 0:
        return commands.SetTarget(number, draw(st.floats(-3, 3)))
    if kind == 1:
        return commands.MoveObstacle(name, number, draw(st.floats(-3, 3)), draw(st.one_of(st.none(), st.floats())))
    if kind == 2:
        return commands.RemoveObstacle(name)
    if kind == 3:
        shape = draw(st.sampled_from([None, "wedge", "line", "column", "circle", "diamond"]))
        return commands.SetFormation(shape=shape, spacing=number)
    if kind == 4:
        return commands.SetController(draw(st.one_of(st.integers(-5, 9), st.just(name))), VillelaControllerConfig())
    if kind == 5:
        size = abs(number) if math.isfinite(number) else 0.1
        try:
            obstacle = draw(st.sampled_from([
                lambda: BoxObstacle(name="fuzz_box", x=0.0, y=0.9, width=min(size, 1.0) or 0.1, height=0.1),
                lambda: CylinderObstacle(name="fuzz_cyl", x=number if math.isfinite(number) else 0.0, y=0.0,
                                         radius=0.05),
            ]))()
        except Exception:
            return commands.RemoveObstacle(name)
        return commands.AddObstacle(obstacle)
    if kind == 6:
        return commands.SetCooperative(draw(st.booleans()))
    return commands.SetAvoidance(draw(st.booleans()))


@st.composite
def command_lists(draw: st.DrawFn) -> list[object]:
    names = ["obstacle_1", "obstacle_2", "leader", "follower_1"]
    return [_command(draw, names) for _ in range(draw(st.integers(1, 6)))]


def _command_case(batch: list[object]) -> None:
    from khepera_lab.sim.commands import CommandError
    from khepera_lab.sim.simulation import Simulation

    simulation = Simulation(load_scenario("obstacles"))
    simulation.step()
    for command in batch:
        try:
            simulation.submit(command)  # type: ignore[arg-type]
            OUTCOMES["command queued"] += 1
        except CommandError as error:
            assert "\n" not in str(error)
            OUTCOMES["command refused at once"] += 1
        frame = simulation.step()
        OUTCOMES["command rejected when applied"] += sum(e.kind == "rejected" for e in frame.events)
        assert np.isfinite(frame.poses).all() and np.isfinite(frame.distance_error).all()
        assert np.isfinite(frame.d_s) and np.isfinite(np.asarray(frame.goal)).all()
        half = (frame.scenario.arena.width / 2, frame.scenario.arena.height / 2)
        assert (np.abs(frame.poses[:, 0]) <= half[0]).all() and (np.abs(frame.poses[:, 1]) <= half[1]).all()


@_fuzz(FUZZ_CASES)
@given(batch=command_lists())
def test_hostile_lab_commands_are_refused_or_rejected_and_the_world_stays_finite(batch: list[object]) -> None:
    _command_case(batch)


@pytest.mark.slow
@_fuzz(FUZZ_CASES_SLOW)
@given(batch=command_lists())
def test_many_more_hostile_lab_commands(batch: list[object]) -> None:
    _command_case(batch)


# --------------------------------------------------------------------------- train settings
def _setting_text() -> st.SearchStrategy[str]:
    numbers = st.sampled_from(HOSTILE_NUMBERS).map(repr) | st.integers(-(10**20), 10**20).map(str)
    words = st.sampled_from(["none", "true", "brown", "/etc/passwd", "../../x", "[-1]", "[1e6, 1e6]", "", "é"])
    lists = st.lists(numbers, max_size=4).map(lambda xs: "[" + ", ".join(xs) + "]")
    return numbers | words | lists | st.text(max_size=30)


@_fuzz(max(50, FUZZ_CASES // 4))
@given(what=st.sampled_from(["task", "ddpg"]), data=st.data())
def test_train_settings_are_within_their_bounds_or_refused_in_one_line(what: str, data: st.DataObject) -> None:
    from khepera_lab.model.validation import InputError
    from khepera_lab.rl.config import DDPGConfig, TaskConfig, apply_overrides, settings_of

    target = TaskConfig() if what == "task" else DDPGConfig()
    name = data.draw(st.sampled_from(sorted(settings_of(target))))
    text = data.draw(_setting_text())
    try:
        apply_overrides(target, [f"{name}={text}"], what)
    except InputError as error:
        message = str(error)
        assert "\n" not in message and message.startswith(f"--{what} ") and len(message) < 600
        return
    value = getattr(target, name)
    values = value if isinstance(value, tuple) else (value,)
    for item in values:
        if isinstance(item, float):
            assert math.isfinite(item)
        if isinstance(item, int | float) and not isinstance(item, bool):
            assert abs(item) <= 10_000_000, (name, text, value)  # every bound is at most ten million


# ------------------------------------------------------------------------------- sweep specs
SWEEP_BASE = {
    "name": "fuzz",
    "role": "follower",
    "steps": 200,
    "seeds": [0, 1],
    "parameters": {"task.distance_weight": [5.0, 10.0], "ddpg.actor_lr": [1e-3]},
    "fixed": {"task.validation_layouts": 1},
    "evaluation": {"layouts": 2, "seed": 7, "modes": ["on"]},
    "cpus_per_trial": 1,
}


@st.composite
def hostile_sweep_spec(draw: st.DrawFn) -> object:
    """The tiny sweep with 1-3 values replaced by hostile ones (or keys added)."""
    data = copy.deepcopy(SWEEP_BASE)
    for _ in range(draw(st.integers(1, 3))):
        paths = paths_of(data)
        if draw(st.booleans()) and paths:
            set_path(data, draw(st.sampled_from(paths)), draw(scalar()))
        else:
            data[draw(st.sampled_from(["parameters", "fixed", "extra", "search"]))] = draw(scalar())
    return data


@_fuzz(max(50, FUZZ_CASES // 4))
@given(data=hostile_sweep_spec())
def test_a_fuzzed_sweep_spec_loads_within_bounds_or_is_a_one_line_error(data: object, tmp_path_factory) -> None:
    from khepera_lab.model.scenario import ScenarioError
    from khepera_lab.rl.sweep import MAX_TRIALS, load_sweep_spec

    path = tmp_path_factory.mktemp("spec") / "spec.yaml"
    try:
        path.write_text(yaml.safe_dump(data, allow_unicode=True))
    except (ValueError, yaml.YAMLError):  # a value YAML itself cannot write
        return
    try:
        spec = load_sweep_spec(path)
    except ScenarioError as error:
        message = str(error)
        assert "\n" not in message and message.startswith(str(path)) and len(message) < 2000
        return
    assert 1 <= spec.trials <= MAX_TRIALS and spec.steps <= 10_000_000


# ------------------------------------------------------------------------------------ evaluate
FAULT_FIELDS = ["packet_loss", "latency_steps", "blackout", "ir_dropout", "ir_table_noise", "stuck", "nope", ""]
EVALUATE_OPTIONS = {
    "--seed": OPTION_VALUES,
    "--sets": st.one_of(
        st.sampled_from(["villela", "ddpg", "villela,villela", ",", " ", "villela,nope", "../../etc/passwd"]),
        st.text(max_size=20),
    ),
    "--modes": st.one_of(st.sampled_from(["on", "off", "both", "ON", ""]), st.text(max_size=6)),
    "--fault": st.builds(lambda field, value: f"{field}={value}", st.sampled_from(FAULT_FIELDS), OPTION_VALUES),
    "--workers": st.sampled_from(["0", "-1", "x", "1e9", "3000000", "nan", ""]),
    "--address": st.sampled_from(["", "nope", "http://x:1", "127.0.0.1:99999", "a" * 300, "ray://", "::"]),
    "--set-file": st.sampled_from(["/dev/zero", "/etc/passwd", "/nonexistent.yaml", "{tmp}/set.yaml"]),
    "--robustness": st.just(None),
}
SET_FILES = [
    "name: mine\nleader: {type: villela}\nfollower: {type: villela}\n",
    "name: mine\nleader: {type: villela, k_v: nan}\nfollower: {type: villela}\n",
    "name: villela\nleader: {type: villela}\nfollower: {type: villela}\n",
    "a: &a [1, 2]\nb: [*a, *a]\n",
    "name: mine\nleader: " + "[" * 500 + "]" * 500 + "\n",
    "name: mine\nleader: {type: ddpg, policy: /etc/passwd}\nfollower: {type: villela}\n",
]


@pytest.mark.slow
@_fuzz(60)
@given(
    options=st.lists(st.sampled_from(sorted(EVALUATE_OPTIONS)), min_size=1, max_size=3, unique=True),
    data=st.data(),
    set_file=st.sampled_from(SET_FILES),
)
def test_hostile_evaluate_options_end_in_a_one_line_error_or_a_finite_table(
    options: list[str], data: st.DataObject, set_file: str, tmp_path_factory: pytest.TempPathFactory,
    capsys: pytest.CaptureFixture,
) -> None:
    """``evaluate`` with up to three hostile options (one layout, one mode unless they say otherwise): a
    one-line error naming what is wrong, or a suite whose summary holds only finite numbers."""
    tmp = tmp_path_factory.mktemp("evaluate")
    (tmp / "set.yaml").write_text(set_file)
    out = tmp / "out"
    argv = ["evaluate", "--no-progress", "--layouts", "1", "--out", str(out)]
    if "--modes" not in options:
        argv += ["--modes", "on"]
    if "--sets" not in options:
        argv += ["--sets", "villela"]
    for option in options:
        value = data.draw(EVALUATE_OPTIONS[option], label=option)
        argv += [option] if value is None else [option, value.replace("{tmp}", str(tmp))]
    capsys.readouterr()
    try:
        code = main(argv)
    except SystemExit as stop:  # argparse's own refusals
        code = stop.code
    err = capsys.readouterr().err
    if code == 2:
        lines = [line for line in err.splitlines() if line.strip()]
        assert len(lines) == 1 and "Traceback" not in err, err
        OUTCOMES["evaluate: one-line error"] += 1
        return
    assert code == 0, f"exit {code} for {argv}: {err[-2000:]}"
    summary = out / ("robustness.json" if "--robustness" in options else "summary.json")
    numbers = _numbers(json.loads(summary.read_text(), parse_constant=_no_constants))
    assert numbers and all(math.isfinite(v) for v in numbers)
    OUTCOMES["evaluate: finite table"] += 1
