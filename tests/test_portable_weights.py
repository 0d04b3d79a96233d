"""The same training gives the same weights' file wherever it writes: no wall time, path or machine in it."""

from __future__ import annotations

import json
from pathlib import Path

from safetensors import safe_open

from khepera_lab.rl.config import default_task
from khepera_lab.rl.train import run_training


def test_the_weights_file_is_the_same_from_two_folders_and_keeps_no_machine_values(tmp_path: Path) -> None:
    files = []
    for name in ("first", "some/other/place"):
        out = tmp_path / name
        task = default_task("follower")
        task.validate_every, task.init_law = 0, "none"
        run_training("follower", out, seed=1, steps=300, task=task, progress=False, eval_episodes=0,
                     command_line=f"khepera-lab train follower --seed 1 --steps 300 --out {out}")
        files.append(out / "policy.safetensors")
    assert files[0].read_bytes() == files[1].read_bytes()
    with safe_open(str(files[0]), "numpy") as handle:
        metadata = json.loads(handle.metadata()["config"])
    for key in ("command_line", "wall_time_s", "machine", "updates_per_s"):
        assert key not in metadata
    assert str(tmp_path) not in json.dumps(metadata)
    # config.json beside it still says how and where it was made.
    config = json.loads((files[1].parent / "config.json").read_text())
    assert "some/other/place" in config["command_line"] and config["wall_time_s"] > 0
