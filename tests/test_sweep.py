"""Sweeps and evaluation on a real local Ray (2 CPUs, no dashboard, 127.0.0.1): a 2-trial sweep with tiny
budgets, interrupted and resumed, its best policy exported and driving a robot; ``evaluate --workers 2``
row for row equal to ``evaluate``; sweep specs and Ray options refused in one line."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from khepera_lab.cli import main
from khepera_lab.controllers.base import Observation, make_controller
from khepera_lab.model.robot import KheperaIV
from khepera_lab.model.scenario import DDPGControllerConfig, ScenarioError
from khepera_lab.rl.sweep import load_sweep_spec

from .helpers import wait_for

TINY_SWEEP = {
    "name": "tiny",
    "role": "follower",
    "steps": 200,
    "seeds": [3],
    "parameters": {"task.distance_weight": [5.0, 10.0]},
    "fixed": {"task.validate_every": 0, "task.init_law": "none"},
    "evaluation": {"layouts": 2, "modes": ["on"]},
    "eval_episodes": 2,
}


def _sweep_command(spec: Path, out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "khepera_lab.cli", "sweep", str(spec), "--out", str(out), *extra]


@pytest.mark.slow
def test_a_sweep_streams_results_resumes_after_an_interruption_and_exports_its_best(tmp_path: Path) -> None:
    spec = tmp_path / "tiny.yaml"
    spec.write_text(yaml.safe_dump(TINY_SWEEP))
    out = tmp_path / "sweep"
    # One trial at a time, so that the interruption comes between the first and the second.
    first = subprocess.Popen(
        _sweep_command(spec, out, "--workers", "1"),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    try:
        wait_for(lambda: len(list((out / "trials").glob("*/result.json"))) >= 1, timeout=240, what="a first trial")
        asked = time.monotonic()
        first.send_signal(signal.SIGINT)
        output, _ = first.communicate(timeout=120)
        stopped_after = time.monotonic() - asked
    finally:
        if first.poll() is None:
            first.kill()
    finished = list((out / "trials").glob("*/result.json"))
    assert first.returncode == 130, output[-2000:]
    print(f"the sweep stopped {stopped_after:.1f} s after Ctrl+C")
    assert stopped_after < 10.0, output[-2000:]  # the bound: stopped within 10 s of being asked
    assert len(finished) == 1, output[-2000:]
    assert "the same command resumes it" in output
    kept = {path: path.read_text() for path in finished}
    policy_time = (finished[0].parent / "policy.safetensors").stat().st_mtime_ns

    resumed = subprocess.run(
        _sweep_command(spec, out, "--workers", "2", "--export-best", str(tmp_path / "best")),
        capture_output=True,
        text=True,
        timeout=400,
    )
    assert resumed.returncode == 0, resumed.stdout[-2000:] + resumed.stderr[-2000:]
    # The finished trial was not trained again; the other one ran.
    assert all(path.read_text() == text for path, text in kept.items())
    assert (finished[0].parent / "policy.safetensors").stat().st_mtime_ns == policy_time
    rows = list(csv.DictReader((out / "results.csv").open()))
    assert len(rows) == 2
    assert sorted(float(r["task.distance_weight"]) for r in rows) == [5.0, 10.0]
    assert [int(r["rank"]) for r in rows] == [1, 2]
    scores = [float(r["median_total_iae_ratio"]) for r in rows]
    assert scores == sorted(scores) and all(s > 0 for s in scores)
    assert all(float(r["wall_time_s"]) >= float(r["train_s"]) > 0 for r in rows)
    assert all(Path(r["learning_curve"]).is_file() for r in rows)
    assert "2 of 2 trials" in (out / "ranked.md").read_text()
    assert (out / "sweep.png").stat().st_size > 5000
    assert len((out / "trials.jsonl").read_text().splitlines()) == 2

    best = tmp_path / "best"
    for name in ("policy.safetensors", "config.json", "command.txt", "learning_curve.csv", "sweep_result.json"):
        assert (best / name).is_file(), name
    assert json.loads((best / "sweep_result.json").read_text())["key"] == rows[0]["key"]
    controller = make_controller(DDPGControllerConfig(policy=str(best), cooperative_policy=None), KheperaIV())
    v_left, v_right = controller.wheel_speeds(Observation(d=0.5, e=0.3, role="follower", ir_distance=(0.2,) * 8))
    assert abs(v_left) <= 0.1 + 1e-9 and abs(v_right) <= 0.1 + 1e-9 and (v_left, v_right) != (0.0, 0.0)
    # A second export to the same place is refused: it would overwrite a policy.
    again = main(["sweep", str(spec), "--out", str(out), "--workers", "2", "--export-best", str(best)])
    assert again == 2


@pytest.mark.slow
def test_evaluate_on_two_ray_workers_equals_the_single_process_table(tmp_path: Path) -> None:
    common = ["evaluate", "--layouts", "3", "--modes", "both", "--no-progress"]
    assert main([*common, "--out", str(tmp_path / "one")]) == 0
    assert main([*common, "--out", str(tmp_path / "ray"), "--workers", "2"]) == 0
    single = (tmp_path / "one" / "runs.csv").read_text()
    assert single == (tmp_path / "ray" / "runs.csv").read_text()
    assert len(single.splitlines()) == 1 + 3 * 2 * 2
    assert (tmp_path / "one" / "summary.md").read_text() == (tmp_path / "ray" / "summary.md").read_text()


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"parameters": {"task.no_such_field": [1]}}, "no_such_field"),
        ({"parameters": {"oops": [1]}}, "task.FIELD or ddpg.FIELD"),
        ({"parameters": {"task.distance_weight": ["many"]}}, "distance_weight"),
        ({"parameters": {"task.distance_weight": {"low": 1, "high": 2}}}, "search: random"),
        ({"search": "random", "parameters": {"ddpg.actor_lr": {"low": -1, "high": 2, "log": True}}}, "log range"),
        ({"steps": -5}, "steps"),
        ({"seeds": [1, 1]}, "seeds"),
        ({"rank_by": "vibes"}, "rank_by"),
        ({"evaluation": {"modes": ["off"]}}, "rank_mode"),
        ({"name": "../x"}, "name"),
    ],
)
def test_bad_sweep_specs_are_refused_naming_the_field(change: dict, field: str, tmp_path: Path) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump({**TINY_SWEEP, **change}))
    with pytest.raises(ScenarioError) as caught:
        load_sweep_spec(path)
    assert field in str(caught.value) and "\n" not in str(caught.value)


def test_yaml_on_and_off_are_modes_not_booleans(tmp_path: Path) -> None:
    path = tmp_path / "modes.yaml"
    path.write_text(
        "name: modes\nsteps: 100\nparameters: {task.distance_weight: [1.0, 2.0]}\n"
        "evaluation: {modes: [on, off]}\nrank_mode: off\n"
    )
    spec = load_sweep_spec(path)
    assert spec.evaluation.modes == ("on", "off") and spec.rank_mode == "off" and spec.trials == 2


@pytest.mark.parametrize(
    "argv",
    [
        ["evaluate", "--layouts", "1", "--workers", "0"],
        ["evaluate", "--layouts", "1", "--address", "http://example.org"],
        ["evaluate", "--layouts", "1", "--address", "x" * 300 + ":1"],
    ],
)
def test_bad_ray_options_get_one_line(argv: list[str], capsys: pytest.CaptureFixture) -> None:
    with pytest.raises(SystemExit) as stopped:
        main(argv)
    assert stopped.value.code == 2
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and ("--workers" in error or "--address" in error)


def _listening() -> set[tuple[str, int]]:
    """Every listening TCP socket of this machine as (address, port), from /proc/net/tcp and tcp6."""
    import ipaddress

    found = set()
    for name, width in (("/proc/net/tcp", 8), ("/proc/net/tcp6", 32)):
        for line in Path(name).read_text().splitlines()[1:]:
            fields = line.split()
            if fields[3] != "0A":  # LISTEN
                continue
            address, port = fields[1].split(":")
            raw = bytes.fromhex(address)
            # The kernel prints each 32-bit word in host (little-endian) order.
            words = b"".join(raw[i : i + 4][::-1] for i in range(0, len(raw), 4))
            ip = ipaddress.ip_address(words) if width == 8 else ipaddress.IPv6Address(words)
            if isinstance(ip, ipaddress.IPv6Address) and ip.ipv4_mapped is not None:
                ip = ip.ipv4_mapped
            found.add((str(ip), int(port, 16)))
    return found


@pytest.mark.slow
def test_a_local_ray_listens_on_loopback_only() -> None:
    """A sweep on a classroom laptop must not open Ray's unauthenticated servers to the network."""
    import ipaddress
    import tempfile

    from khepera_lab.experiments import distributed
    from khepera_lab.experiments.distributed import start_ray, stop_ray

    system_sessions = set(Path(tempfile.gettempdir(), "ray").glob("session_*"))
    before = _listening()
    ray = start_ray(None, 2)
    try:
        assert ray.get(ray.remote(lambda: 41 + 1).remote()) == 42  # workers are up
        opened = _listening() - before
        assert opened, "Ray opened no server?"
        assert all(ipaddress.ip_address(ip).is_loopback for ip, _ in opened), sorted(opened)
        session = Path(distributed._LOCAL_TEMP)
        assert session.is_dir() and list(session.glob("session_*"))
    finally:
        stop_ray()
    # Ray's session went with it, and none was left in the system temp directory.
    assert not session.exists()
    assert set(Path(tempfile.gettempdir(), "ray").glob("session_*")) == system_sessions


def test_without_ray_sweep_says_how_to_install_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "ray" else real(name, *a))
    spec = tmp_path / "tiny.yaml"
    spec.write_text(yaml.safe_dump(TINY_SWEEP))
    assert main(["sweep", str(spec), "--out", str(tmp_path / "out")]) == 2
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and "pip install 'khepera-lab[sweep]'" in error
    assert not (tmp_path / "out").exists()


# ------------------------------------------------------ FIELD=VALUE: one reader for train, faults, sweeps
def _task_and_ddpg():
    from khepera_lab.rl.config import default_ddpg, default_task

    return default_task("follower"), default_ddpg("follower")


@pytest.mark.parametrize(
    ("assignment", "field", "value"),
    [
        ("conflict_weight=20", "conflict_weight", 20.0),
        ("distance_weight=1e-3", "distance_weight", 0.001),
        ("max_obstacles=010", "max_obstacles", 10),  # YAML 1.2: not octal
        ("validate_every=1_000", "validate_every", 1000),  # what int() always took
        ("avoidance=tRuE", "avoidance", True),
        ("avoidance=false", "avoidance", False),
        ("init_policy=none", "init_policy", None),
        ("init_policy=2024", "init_policy", "2024"),  # a name is taken as written
        ("features=[\"e\", \"d\", \"d_fine\"]", "features", ("e", "d", "d_fine")),
        ("features=[e, d]", "features", ("e", "d")),
        ("target_distance=0.2,1.0", "target_distance", (0.2, 1.0)),
    ],
)
def test_task_settings_are_read_as_yaml_values_of_their_fields_type(assignment: str, field: str, value) -> None:
    from khepera_lab.rl.config import apply_overrides

    task, _ = _task_and_ddpg()
    assert apply_overrides(task, [assignment], "task") == [assignment]
    assert getattr(task, field) == value and type(getattr(task, field)) is type(value)


@pytest.mark.parametrize(
    ("what", "assignment", "words"),
    [
        ("task", "distance_weight=many", "--task distance_weight: 'many' is not a finite number"),
        ("task", "distance_weight=nan", "'nan' is not a finite number"),
        ("task", "distance_weight=.inf", "'.inf' is not a finite number"),
        ("task", "max_obstacles=true", "--task max_obstacles: 'true' is not a whole number"),
        ("task", "max_obstacles=2.5", "'2.5' is not a whole number"),
        ("task", "avoidance=maybe", "--task avoidance: 'maybe' is not true or false"),
        ("task", "arena=[4, 3, 2]", "--task arena: '[4, 3, 2]' is not a list of 2 numbers"),
        ("task", "role=leader", "--task 'role=leader': expected FIELD=VALUE with FIELD one of"),
        ("task", "no_such_field=1", "'no_such_field=1': expected FIELD=VALUE"),
        ("task", "conflict_weight", "expected FIELD=VALUE"),
        ("task", "episode_steps=[1, 2", "--task episode_steps: '[1, 2' is not a YAML value"),
        ("task", "episode_steps=" + "9" * 5000, "longer than"),
        ("ddpg", "noise=pink", "--ddpg noise: 'pink' is not one of 'gaussian', 'ou'"),
        ("ddpg", "actor_hidden=64", "--ddpg actor_hidden: '64' is not a list of whole numbers"),
        ("ddpg", "seed=3", "--ddpg 'seed=3': expected FIELD=VALUE"),
    ],
)
def test_bad_settings_are_refused_in_one_line_naming_field_and_value(what: str, assignment: str, words: str) -> None:
    from khepera_lab.model.validation import InputError
    from khepera_lab.rl.config import apply_overrides

    task, ddpg = _task_and_ddpg()
    with pytest.raises(InputError) as caught:
        apply_overrides(task if what == "task" else ddpg, [assignment], what)
    assert words in str(caught.value) and "\n" not in str(caught.value)


@pytest.mark.parametrize(
    ("assignment", "field", "value"),
    [
        ("packet_loss=0.3", "packet_loss", 0.3),
        ("latency_steps=4", "latency_steps", 4),
        ("blackout=5,20", "blackout", (5.0, 20.0)),
        ("blackout=5, 20", "blackout", (5.0, 20.0)),
        ("blackout=[5, 20]", "blackout", (5.0, 20.0)),
        ("blackout=none", "blackout", None),
        ("ir_table_noise=on", "ir_table_noise", True),
        ("ir_table_noise=1", "ir_table_noise", True),
        ("ir_table_noise=FALSE", "ir_table_noise", False),
        ("drop_timeout=2", "drop_timeout", 2.0),
    ],
)
def test_fault_options_are_read_by_the_same_reader(assignment: str, field: str, value) -> None:
    import argparse

    from khepera_lab.cli.options import faults_from
    from khepera_lab.model.scenario import FaultsConfig

    faults = faults_from(argparse.Namespace(fault=[assignment], robot_fault=["follower_1:stop@3"]), FaultsConfig())
    assert getattr(faults, field) == value and faults.robot_faults[0].robot == "follower_1"


@pytest.mark.parametrize(
    ("assignment", "words"),
    [
        ("packet_loss=nan", "--fault packet_loss: 'nan' is not a finite number"),
        ("packet_loss=1.5", "--fault packet_loss: input should be less than or equal to 1, got '1.5'"),
        ("latency_steps=-1", "--fault latency_steps: input should be greater than or equal to 0"),
        ("blackout=20,5", "--fault: blackout must be (start, end) with start <= end, got (20.0, 5.0)"),
        ("ir_table_noise=maybe", "--fault ir_table_noise: 'maybe' is not true or false"),
        ("radio=broken", "--fault 'radio=broken': expected FIELD=VALUE with FIELD one of blackout"),
    ],
)
def test_bad_fault_options_are_refused_in_one_line(assignment: str, words: str) -> None:
    import argparse

    from khepera_lab.cli.options import faults_from
    from khepera_lab.model.scenario import FaultsConfig
    from khepera_lab.model.validation import InputError

    with pytest.raises(InputError) as caught:
        faults_from(argparse.Namespace(fault=[assignment], robot_fault=[]), FaultsConfig())
    assert words in str(caught.value) and "\n" not in str(caught.value)


def test_a_sweeps_settings_are_checked_as_trains_are() -> None:
    from khepera_lab.rl.sweep import train_configs

    task, ddpg, applied = train_configs(
        "follower", {"task.avoidance": False, "task.init_policy": "none", "ddpg.actor_hidden": [32, 32]}
    )
    assert task.avoidance is False and task.init_policy is None and ddpg.actor_hidden == (32, 32)
    assert applied == ["task.avoidance=false", "task.init_policy=none", "ddpg.actor_hidden=[32, 32]"]
    with pytest.raises(ValueError, match=r"task\.max_obstacles: 'true' is not a whole number"):
        train_configs("follower", {"task.max_obstacles": True})
    with pytest.raises(ValueError, match=r"task\.speed: unknown setting"):
        train_configs("follower", {"task.speed": 1.0})


@pytest.mark.parametrize(
    ("what", "assignment"),
    [
        ("ddpg", "actor_hidden=[-1]"), ("ddpg", "actor_hidden=[1000000, 1000000]"), ("ddpg", "buffer_size=10**12"),
        ("ddpg", "buffer_size=1000000000000"), ("ddpg", "threads=100000"), ("ddpg", "gamma=1e308"),
        ("ddpg", "noise=brown"), ("ddpg", "batch_size=0"), ("ddpg", "tau=0"), ("ddpg", "actor_lr=-1"),
        ("ddpg", "total_steps=0"), ("ddpg", "smooth_temporal=-0.1"), ("task", "episode_steps=-1"),
        ("task", "init_policy=/etc/passwd"), ("task", "follower_policy=../../../x"), ("task", "wheel_limit=5"),
        ("task", "arena=[0.1, 3]"), ("task", "obstacle_probability=2"), ("task", "max_obstacles=1000"),
        ("task", "follower_fault_probability=-1"), ("task", "validation_layouts=100000"),
    ],
)
def test_a_train_setting_out_of_its_bounds_is_refused_in_one_line(what: str, assignment: str) -> None:
    from khepera_lab.model.validation import InputError
    from khepera_lab.rl.config import DDPGConfig, TaskConfig, apply_overrides

    target = DDPGConfig() if what == "ddpg" else TaskConfig()
    before = dict(vars(target))
    with pytest.raises(InputError) as refused:
        apply_overrides(target, [assignment], what)
    message = str(refused.value)
    assert message.startswith(f"--{what} {assignment.partition('=')[0]}") and "\n" not in message
    assert vars(target) == before


def test_a_sweep_refuses_a_folder_it_did_not_create(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    spec = tmp_path / "tiny.yaml"
    spec.write_text(yaml.safe_dump(TINY_SWEEP))
    handed = tmp_path / "handed"
    (handed / "tune").mkdir(parents=True)
    (handed / "tune" / "tuner.pkl").write_bytes(b"cos\nsystem\n(S'touch /tmp/pwned'\ntR.")  # a crafted pickle
    assert main(["sweep", str(spec), "--out", str(handed)]) == 2
    error = capsys.readouterr().err.strip()
    assert "not a sweep's folder" in error and len(error.splitlines()) == 1
    assert sorted(p.name for p in handed.rglob("*")) == ["tune", "tuner.pkl"]  # nothing written, nothing run


@pytest.mark.parametrize("kind", ["file", "folder with a config"])
def test_an_export_destination_that_holds_something_is_refused_before_any_trial(
    kind: str, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    spec = tmp_path / "tiny.yaml"
    spec.write_text(yaml.safe_dump(TINY_SWEEP))
    destination = tmp_path / "best"
    if kind == "file":
        destination.write_text("mine")
    else:
        destination.mkdir()
        (destination / "config.json").write_text("{}")
    out = tmp_path / "sweep"
    assert main(["sweep", str(spec), "--out", str(out), "--export-best", str(destination)]) == 2
    error = capsys.readouterr().err.strip()
    assert "--export-best" in error and str(destination) in error and len(error.splitlines()) == 1
    assert not out.exists()  # refused before the sweep's folder was made: no trial ran


HOSTILE_SPECS = {
    "alias bomb": 'a: &a ["x", "x", "x"]\nb: [*a, *a, *a]\n'
    "name: x\nsteps: 100\nparameters: {task.distance_weight: [1]}\n",
    "deep": "name: x\nsteps: 100\nparameters: {task.distance_weight: " + "[" * 1000 + "]" * 1000 + "}\n",
    "digits": "name: x\nsteps: 1" + "0" * 5000 + "\nparameters: {task.distance_weight: [1]}\n",
    "huge grid": "name: x\nsteps: 100\nparameters:\n"
    + "".join(f"  {f}: [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95]\n"
              for f in ("task.distance_weight", "task.heading_fade", "task.arrival_bonus", "task.conflict_weight",
                        "ddpg.tau", "ddpg.gamma")),
    "tiny rate": "name: x\nsteps: 100\nparameters: {ddpg.actor_lr: [1e-300]}\n",
    "too many cpus": "name: x\nsteps: 100\ncpus_per_trial: 64\nparameters: {task.distance_weight: [1]}\n",
}


@pytest.mark.parametrize("kind", sorted(HOSTILE_SPECS))
def test_a_hostile_sweep_spec_is_a_one_line_error_before_any_trial(
    kind: str, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    spec = tmp_path / "spec.yaml"
    spec.write_text(HOSTILE_SPECS[kind])
    assert main(["sweep", str(spec), "--out", str(tmp_path / "out"), "--workers", "1"]) == 2
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1 and "Traceback" not in error, error
    assert not (tmp_path / "out" / "trials").exists()
