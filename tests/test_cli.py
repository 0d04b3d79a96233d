"""The command line: help texts, `run` outputs and their columns, `compare`'s table and JSON."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest

from khepera_lab.cli import main
from khepera_lab.experiments.layouts import SuiteConfig, generate_layout
from khepera_lab.experiments.recorder import COLUMNS


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "khepera_lab.cli", *args], capture_output=True, text=True, timeout=300
    )


@pytest.mark.parametrize(
    "command", [[], ["run"], ["compare"], ["scenarios"], ["report"], ["serve"], ["train"], ["surface"]]
)
def test_every_command_explains_itself(command: list[str]) -> None:
    done = _cli(*command, "--help")
    assert done.returncode == 0
    assert "usage: khepera-lab" in done.stdout and len(done.stdout) > 200


def test_run_writes_the_trajectory_metrics_and_scenario(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    out = tmp_path / "run"
    assert main(["run", "formation", "--duration", "2", "--seed", "3", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "IAE" in printed and "follower_2" in printed
    with (out / "trajectory.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    assert list(rows[0]) == COLUMNS  # whose first 16 the simulation tests pin to the list
    assert {"d", "e", "d_s", "reward", "target_x", "target_y"} <= set(rows[0])
    assert len(rows) == 40 * 3
    assert [r["robot"] for r in rows[:3]] == ["leader", "follower_1", "follower_2"]
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["leader"]["iae"] > 0 and len(metrics["robots"]) == 3
    assert "seed: 3" in (out / "scenario.yaml").read_text()
    assert (out / "trajectory.parquet").stat().st_size > 0


def test_compare_obstacles_prints_iae_and_ise_per_robot() -> None:
    done = _cli("compare", "obstacles", "--sets", "villela", "--duration", "10")
    assert done.returncode == 0, done.stderr
    assert "IAE leader" in done.stdout and "ISE follower_2" in done.stdout and "IAE total" in done.stdout


def test_compare_json_is_machine_readable(capsys: pytest.CaptureFixture) -> None:
    assert (
        main(["compare", "formation", "--sets", "villela", "--modes", "both", "--duration", "5", "--json"])
        == 0
    )
    rows = json.loads(capsys.readouterr().out)
    assert [(r["controllers"], r["cooperative"]) for r in rows] == [("villela", False), ("villela", True)]
    assert rows[0]["metrics"]["robots"][0]["name"] == "leader"


def test_unknown_controller_set_is_a_clear_error(capsys: pytest.CaptureFixture) -> None:
    assert main(["compare", "formation", "--sets", "pid"]) == 2
    assert "unknown controller set" in capsys.readouterr().err


def test_scenarios_lists_and_exports(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert main(["scenarios"]) == 0
    assert "obstacles" in capsys.readouterr().out
    assert main(["scenarios", "--export", "single", str(tmp_path / "mine.yaml")]) == 0
    assert main(["run", str(tmp_path / "mine.yaml"), "--duration", "1", "--out", str(tmp_path / "o")]) == 0


def test_evaluate_with_a_fault_writes_its_summary_with_the_fault(tmp_path: Path) -> None:
    out = tmp_path / "eval"
    code = main(["evaluate", "--layouts", "1", "--sets", "villela", "--modes", "on", "--fault",
                 "packet_loss=0.3", "--out", str(out), "--no-progress"])
    assert code == 0
    suite = json.loads((out / "summary.json").read_text())["suite"]
    assert suite["faults"]["packet_loss"] == 0.3 and (out / "summary.md").is_file()


def test_evaluate_runs_with_the_fallback_and_without_it_when_asked(tmp_path: Path) -> None:
    for flag, expected in (([], True), (["--no-fallback"], False)):
        out = tmp_path / str(expected)
        assert main(["evaluate", "--layouts", "1", "--sets", "ddpg", "--modes", "off", *flag,
                     "--out", str(out), "--no-progress"]) == 0
        summary = json.loads((out / "summary.json").read_text())
        assert summary["suite"]["fallback"] is expected
        assert f"liveness fallback {'on' if expected else 'off'}" in (out / "summary.md").read_text()
        assert "fallback_handovers" in summary["runs"][0]
        if not expected:
            assert summary["runs"][0]["fallback_handovers"] == 0


def test_evaluate_runs_the_fallback_without_its_pass_by_when_asked(tmp_path: Path) -> None:
    for flag, expected in (([], True), (["--no-pass-by"], False)):
        out = tmp_path / str(expected)
        assert main(["evaluate", "--layouts", "1", "--sets", "villela", "--modes", "off", *flag,
                     "--out", str(out), "--no-progress"]) == 0
        summary = json.loads((out / "summary.json").read_text())
        assert summary["suite"]["fallback"] is True and summary["suite"]["pass_by"] is expected
        header = (out / "summary.md").read_text().splitlines()[0]
        assert ("without pass-by" in header) is (not expected)


def test_evaluate_runs_the_fallback_without_its_drift_test_when_asked(tmp_path: Path) -> None:
    out = tmp_path / "no_drift"
    assert main(["evaluate", "--layouts", "1", "--sets", "villela", "--modes", "off", "--no-drift",
                 "--out", str(out), "--no-progress"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["suite"]["drift"] is False and summary["suite"]["pass_by"] is True
    assert "on without drift test" in (out / "summary.md").read_text().splitlines()[0]
    assert generate_layout(2025, 0, SuiteConfig(drift=False)).fallback.drift == 0.0
    assert generate_layout(2025, 0, SuiteConfig()).fallback.drift == 0.25


def test_the_robustness_sweep_takes_the_suite_settings_the_pass_by_included(tmp_path: Path) -> None:
    out = tmp_path / "robust"
    assert main(["evaluate", "--robustness", "--layouts", "1", "--sets", "villela", "--no-pass-by",
                 "--out", str(out), "--no-progress"]) == 0
    record = json.loads((out / "robustness.json").read_text())
    assert record["fallback"] is True and record["pass_by"] is False and record["rows"]


@pytest.mark.parametrize(
    ("extra", "named"),
    [(["--robustness", "--fault", "packet_loss=nan"], "--fault"), (["--robustness", "--workers", "2"], "--workers"),
     (["--robustness", "--address", "127.0.0.1:1"], "--address")],
)
def test_evaluate_refuses_what_it_would_ignore_or_overwrite_before_any_work(
    extra: list[str], named: str, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    assert main(["evaluate", *extra, "--out", str(tmp_path / "r")]) == 2
    error = capsys.readouterr().err.strip()
    assert named in error and len(error.splitlines()) == 1 and not (tmp_path / "r").exists()
    taken = tmp_path / "a_file"
    taken.write_text("mine")
    assert main(["evaluate", "--layouts", "1", "--out", str(taken)]) == 2
    assert "is a file" in capsys.readouterr().err and taken.read_text() == "mine"


@pytest.mark.parametrize("kind", ["deep", "big", "alias", "fifo", "device"])
def test_a_hostile_set_file_is_refused_in_one_line(kind: str, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    import os

    path = tmp_path / f"{kind}.yaml"
    if kind == "deep":
        path.write_text("name: x\nleader: " + "[" * 1000 + "]" * 1000 + "\n")
    elif kind == "big":
        path.write_text("#" * 2_000_000)
    elif kind == "alias":
        path.write_text("a: &a [1, 2]\nb: [*a, *a]\n")
    elif kind == "fifo":
        os.mkfifo(path)
    else:
        path = Path("/dev/zero")
    assert main(["evaluate", "--layouts", "1", "--set-file", str(path), "--out", str(tmp_path / "out")]) == 2
    error = capsys.readouterr().err.strip()
    assert str(path) in error and len(error.splitlines()) == 1 and "Traceback" not in error


def test_a_ray_address_where_nothing_listens_is_a_one_line_error_not_a_hang(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    import time

    import ray  # noqa: F401  (in the dev extra: its absence is a failure, not a skip)

    started = time.monotonic()
    out = str(tmp_path / "o")
    code = main(["evaluate", "--layouts", "1", "--address", "127.0.0.1:1", "--out", out, "--no-progress"])
    assert code == 2 and time.monotonic() - started < 30
    error = capsys.readouterr().err.strip()
    assert "cannot reach the Ray cluster at '127.0.0.1:1'" in error and len(error.splitlines()) == 1


def test_a_robot_fault_on_no_robot_and_a_report_into_a_file_are_one_line_errors(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    assert main(["run", "single", "--robot-fault", "follower_1:stop@1", "--out", str(tmp_path / "r")]) == 2
    error = capsys.readouterr().err.strip()
    assert "no robot named 'follower_1'" in error and "pydantic" not in error and len(error.splitlines()) == 1
    taken = tmp_path / "taken"
    taken.write_text("mine")
    assert main(["report", "--out", str(taken)]) == 2
    captured = capsys.readouterr()
    assert "is a file" in captured.err and "report:" not in captured.err.replace("khepera-lab report:", "")
