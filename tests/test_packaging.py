"""The wheel carries everything `khepera-lab` needs outside a checkout: scenarios, data, app, assets."""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--quiet", "-w", str(out), str(ROOT)],
        check=True,
        timeout=600,
        capture_output=True,
    )
    (path,) = out.glob("khepera_lab-*.whl")
    return path


def test_the_wheel_holds_the_package_data_the_app_and_the_shipped_assets(wheel: Path) -> None:
    names = set(zipfile.ZipFile(wheel).namelist())
    for required in (
        "khepera_lab/scenarios/formation.yaml",
        "khepera_lab/data/khepera_iv.toml",
        "khepera_lab/data/ir_response_webots.csv",
        "app/cli.py",
        "khepera_lab/cli.py",
    ):
        assert required in names
    shipped = {
        name.removeprefix("khepera_lab/_assets/") for name in names if name.startswith("khepera_lab/_assets/")
    }
    in_checkout = {
        p.relative_to(ROOT / "assets").as_posix() for p in (ROOT / "assets").rglob("*") if p.is_file()
    }
    assert shipped == in_checkout
    assert any(name.endswith(".safetensors") for name in shipped)


def test_the_unpacked_wheel_runs_ddpg_from_its_own_assets(wheel: Path, tmp_path: Path) -> None:
    unpacked = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(unpacked)
    code = (
        "import sys; sys.path.insert(0, sys.argv[1]);"
        "import khepera_lab, khepera_lab.rl.assets as a;"
        "assert khepera_lab.__file__.startswith(sys.argv[1]), khepera_lab.__file__;"
        "print(a.assets_dir());"
        "from khepera_lab.cli import main; sys.exit(main(['run', 'single', '--controllers', 'ddpg',"
        " '--duration', '2', '--out', sys.argv[2]]))"
    )
    done = subprocess.run(
        [sys.executable, "-c", code, str(unpacked), str(tmp_path / "run")],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )
    assert done.returncode == 0, done.stderr
    assert str(unpacked / "khepera_lab" / "_assets") in done.stdout
    assert "ddpg" in done.stdout
