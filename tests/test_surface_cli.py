"""The ``surface`` and ``train`` commands of the CLI, end to end, on real controllers and a real run."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from khepera_lab.cli import main
from khepera_lab.controllers import make_controller
from khepera_lab.controllers.surface import control_surface
from khepera_lab.model.robot import KheperaIV
from khepera_lab.model.scenario import DDPGControllerConfig, VillelaControllerConfig


def _read(path: Path) -> dict[str, np.ndarray]:
    with open(path) as handle:
        rows = list(csv.DictReader(handle))
    return {key: np.array([float(r[key]) for r in rows]) for key in rows[0]}


def test_surface_csv_matches_the_controller_and_png_is_written(tmp_path: Path) -> None:
    assert main(["surface", "villela", "--out", str(tmp_path / "v.csv"), "--resolution", "7", "5"]) == 0
    table = _read(tmp_path / "v.csv")
    assert len(table["e"]) == 35
    villela = make_controller(VillelaControllerConfig(), KheperaIV())
    expected = control_surface(villela, wheel_limit=0.1, resolution=(7, 5))
    assert table["v_left"] == pytest.approx(expected.v_left.ravel(), abs=1e-6)
    assert main(["surface", "ddpg", "--out", str(tmp_path / "d.png"), "--resolution", "9", "5"]) == 0
    assert (tmp_path / "d.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_ddpg_surface_is_sharper_than_villelas() -> None:
    """Paper Fig. 18-19: the trained policy reacts more strongly to the same errors (larger gradients).

    Since turn 43 the shipped follower starts from Villela's law at the wheel limit (twice the default
    law's v_max and ω_max), so its steepest slope is about 2x the default law's (2.1x for turn 43's
    seed 0, 2.3x for turn 44's seed 4); the pairs before,
    trained from scratch, were over 5x (README, the DDPG section)."""
    robot = KheperaIV()
    surfaces = {
        name: control_surface(make_controller(config, robot), wheel_limit=0.1)
        for name, config in (
            ("villela", VillelaControllerConfig()),
            ("ddpg", DDPGControllerConfig(cooperative_policy=None)),
        )
    }

    def steepest(surface) -> float:
        """The steepest slope along e (m/s per rad), 99th percentile over the grid, both wheels."""
        step = surface.e[1] - surface.e[0]
        slopes = np.abs(np.diff(np.stack([surface.v_left, surface.v_right]), axis=2)) / step
        return float(np.percentile(slopes, 99))

    assert steepest(surfaces["ddpg"]) > 1.5 * steepest(surfaces["villela"])


def test_surface_rejects_bad_arguments(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert main(["surface", "villela", "--out", str(tmp_path / "v.txt")]) == 2
    assert ".png or .csv" in capsys.readouterr().err
    assert main(["surface", "no-such-policy", "--out", str(tmp_path / "v.png")]) == 2
    assert "no DDPG policy 'no-such-policy'" in capsys.readouterr().err


def test_train_command_writes_a_loadable_policy(tmp_path: Path) -> None:
    out = tmp_path / "run"
    code = main(
        [
            "train",
            "follower",
            "--seed",
            "3",
            "--steps",
            "300",
            "--out",
            str(out),
            "--no-progress",
            "--eval-episodes",
            "1",
        ]
    )
    assert code == 0
    config = json.loads((out / "config.json").read_text())
    # Everything that makes the folder, the evaluation too (--no-progress changes nothing in it).
    assert config["command_line"] == f"khepera-lab train follower --seed 3 --steps 300 --out {out} --eval-episodes 1"
    assert (out / "command.txt").read_text().strip() == config["command_line"]
    controller = make_controller(DDPGControllerConfig(policy=str(out), cooperative_policy=None), KheperaIV())
    assert controller.name == "ddpg"
