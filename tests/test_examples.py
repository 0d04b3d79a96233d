"""The examples/ ladder runs as a newcomer runs it: each script as its own process, with a small budget.

Every script is run with a deadline (``subprocess.run(timeout=...)`` kills it when the deadline passes),
and its output is checked for what its docstring promises.
"""

from __future__ import annotations

import ast
import re
import subprocess
import sys

from .helpers import ROOT

EXAMPLES = ROOT / "examples"


def run_example(name: str, *args: str, timeout: float = 120) -> str:
    """Run ``examples/name`` with ``args``; its stdout, after checking that it exited with status 0."""
    done = subprocess.run(
        [sys.executable, str(EXAMPLES / name), *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
    )
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    return done.stdout


def test_every_example_is_numbered_documented_and_listed_in_the_readme() -> None:
    scripts = sorted(EXAMPLES.glob("*.py"))
    assert [p.name[:3] for p in scripts] == [f"{k:02d}_" for k in range(1, len(scripts) + 1)]
    readme = (EXAMPLES / "README.md").read_text()
    for script in scripts:
        docstring = ast.get_docstring(ast.parse(script.read_text()))
        assert docstring and f"examples/{script.name}" in docstring, f"{script.name}: say how to run it"
        assert f"({script.name})" in readme, f"{script.name} is not in examples/README.md"


def test_01_runs_a_scenario_headless_and_prints_errors_and_metrics() -> None:
    out = run_example("01_run_headless.py", "3")
    assert len(re.findall(r"^t=\s*\d+\.\d\d s .*leader d=\d\.\d{3} e=[+-]\d\.\d\d .*d_s=", out, re.M)) == 5
    assert "duration 3.00 s" in out and "IAE" in out and "follower_2" in out


def test_02_races_a_registered_controller_against_villela() -> None:
    out = run_example("02_custom_controller.py", "10")
    iae = dict(re.findall(r"^(\w+)\s+total IAE\s+(\d+\.\d\d)", out, re.M))
    assert set(iae) == {"villela", "turn_then_go"}, out
    assert float(iae["villela"]) != float(iae["turn_then_go"])  # the custom controller really drove


def test_03_trains_stable_baselines3_sac_on_the_registered_env() -> None:
    out = run_example("03_sb3_go_to_target.py", "150", timeout=300)
    assert "trained SAC for 150 steps" in out
    assert len(re.findall(r"^episode \d: target \d\.\d\d m away, ended \d\.\d{3} m from it", out, re.M)) == 3


def test_04_evaluates_the_controller_sets_on_the_seeded_suite() -> None:
    out = run_example("04_evaluate_suite.py", "1", timeout=180)
    assert re.search(r"^layout 0: \d followers, \d obstacles, villela ", out, re.M)
    assert re.search(r"^layout 0: \d followers, \d obstacles, ddpg ", out, re.M)
    assert "| villela | on | 1 |" in out and "| ddpg | on | 1 |" in out


def test_05_runs_the_c_robot_program_in_the_loop_and_draws_both_trajectories(tmp_path) -> None:
    figure = tmp_path / "sil.png"
    out = run_example("05_software_in_the_loop.py", "formation", "10", str(figure), timeout=180)
    gap = r"largest gap between the C program's and Python's positions (\d+\.\d+) mm"
    gaps = [float(g) for g in re.findall(gap, out)]
    assert len(gaps) == 3 and max(gaps) < 5.0, out
    assert figure.stat().st_size > 10_000
