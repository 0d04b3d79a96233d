"""The robot program's command pipeline (``deploy/khepera4/control.c`` ``command_wheels``), compiled with
this machine's C compiler and driven from a small harness: the lab's order (the shield, then the
reversal hold, a held command shielded again), checked on the case that made the order matter."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from khepera_lab.controllers.shield import shield_wheels
from khepera_lab.model.robot import KheperaIV, saturate_wheels
from khepera_lab.model.scenario import SafetyConfig

PROGRAM = Path(__file__).resolve().parents[1] / "deploy" / "khepera4"
pytestmark = pytest.mark.skipif(shutil.which("cc") is None, reason="needs a C compiler")

HARNESS = r"""
#include <stdio.h>
#include <stdlib.h>
#include "control.h"

/* argv[1]: reversal_hold (s). The front ray reads the gap the shield keeps; the rest see nothing. The
 * controller asks a left turn and a right turn in turn; one line of wheel speeds per period. */
int main(int argc, char **argv) {
    settings_t s;
    reversal_t reversal = {{0.0, 0.0}, 0};
    double distance[IR_COUNT];
    int k;
    if (argc != 2) return 2;
    settings_defaults(&s);
    s.avoidance = 0;
    s.reversal_hold = atof(argv[1]);
    for (k = 0; k < IR_COUNT; ++k) distance[k] = 0.25;
    distance[3] = s.min_gap;
    for (k = 0; k < 40; ++k) {
        double v_left = k % 2 ? 0.1 : 0.06, v_right = k % 2 ? 0.04 : 0.1;
        command_wheels(&s, &reversal, distance, &v_left, &v_right);
        printf("%.9f %.9f\n", v_left, v_right);
    }
    return 0;
}
"""


@pytest.fixture(scope="module")
def harness(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("pipeline")
    (folder / "harness.c").write_text(HARNESS)
    program = folder / "harness"
    built = subprocess.run(
        ["cc", "-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", f"-I{PROGRAM}", "-o", str(program),
         str(folder / "harness.c"), str(PROGRAM / "control.c"), "-lm"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert built.returncode == 0, built.stderr
    return program


def wheels(harness: Path, hold: float) -> np.ndarray:
    done = subprocess.run([str(harness), repr(hold)], capture_output=True, text=True, timeout=30)
    assert done.returncode == 0, done.stderr
    return np.array([[float(x) for x in line.split()] for line in done.stdout.splitlines()])


def flips(applied: np.ndarray) -> int:
    return int((np.sign(applied[1:]) * np.sign(applied[:-1]) < 0).any(axis=1).sum())


def test_the_shield_turns_the_two_turns_into_opposite_pivots_as_the_lab_does(harness: Path) -> None:
    robot, safety = KheperaIV(), SafetyConfig(enabled=True)
    distances = [0.25] * 8
    distances[3] = safety.min_gap
    expected = [
        saturate_wheels(*shield_wheels(*turn, distances, robot.ir_angles_rad, 0.05, safety), robot.max_wheel_speed)
        for turn in [(0.06, 0.1), (0.1, 0.04)] * 20
    ]
    free = wheels(harness, 0.0)
    assert np.abs(free - np.array(expected)).max() < 1e-9  # the port computes the lab's shield
    assert flips(free) == 39


def test_the_hold_acts_on_the_shielded_command(harness: Path) -> None:
    held = wheels(harness, 0.25)
    assert flips(held) == 0
    assert np.allclose(held, held[0]) and held[0, 0] < 0 < held[0, 1]  # it pivots on, left, as first asked
    assert np.abs(held.mean(axis=1)).max() < 1e-9  # and drives no closer to what the front ray sees
