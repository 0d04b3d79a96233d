"""The wheel carries everything `khepera-lab` needs outside a checkout, and claims no common import name.

The core installs as ``khepera_lab`` and the browser lab (the repository's ``app/``) as
``khepera_lab_app``; a fresh venv gets nothing called ``app``, and ``khepera-lab serve`` runs from it.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import urllib.request
import zipfile
from pathlib import Path

import pytest

from .helpers import ROOT, free_port, wait_for

SERVE_TIMEOUT = 90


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


def top_level_names(wheel: Path) -> set[str]:
    return {name.split("/")[0] for name in zipfile.ZipFile(wheel).namelist()}


def test_the_wheel_claims_only_its_own_import_names(wheel: Path) -> None:
    names = top_level_names(wheel)
    assert names == {"khepera_lab", "khepera_lab_app", "khepera_lab-0.1.0.dist-info"}, names


def test_the_wheel_holds_the_package_data_the_lab_and_the_shipped_assets(wheel: Path) -> None:
    names = set(zipfile.ZipFile(wheel).namelist())
    for required in (
        "khepera_lab/model/scenarios/formation.yaml",
        "khepera_lab/model/data/khepera_iv.toml",
        "khepera_lab/model/data/ir_response_webots.csv",
        "khepera_lab/model/data/ir_noise_webots.csv",
        "khepera_lab_app/cli.py",
        "khepera_lab_app/server.py",
        "khepera_lab/cli/command.py",
        "khepera_lab/sim/simulation.py",
        "khepera_lab/_deploy/khepera4/main.c",
        "khepera_lab/_deploy/khepera4/Makefile",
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


# Runs the code with the checkout removed from sys.path, so that only the unpacked wheel can be found.
WITHOUT_CHECKOUT = (
    "import sys, pathlib; site, root = sys.argv[1], pathlib.Path(sys.argv[2]).resolve();"
    "sys.path[:] = [site] + [p for p in sys.path if p and pathlib.Path(p).resolve() != root];"
)


def test_the_unpacked_wheel_runs_ddpg_from_its_own_assets(wheel: Path, tmp_path: Path) -> None:
    unpacked = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(unpacked)
    code = WITHOUT_CHECKOUT + (
        "import khepera_lab, khepera_lab.model.assets as a;"
        "assert khepera_lab.__file__.startswith(site), khepera_lab.__file__;"
        "print(a.assets_dir());"
        "from khepera_lab.cli import main; sys.exit(main(['run', 'single', '--controllers', 'ddpg',"
        " '--duration', '2', '--out', sys.argv[3]]))"
    )
    done = subprocess.run(
        [sys.executable, "-c", code, str(unpacked), str(ROOT), str(tmp_path / "run")],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )
    assert done.returncode == 0, done.stderr
    assert str(unpacked / "khepera_lab" / "_assets") in done.stdout
    assert "ddpg" in done.stdout


def serve_and_fetch(command: list[str], cwd: Path, env: dict[str, str] | None = None) -> tuple[str, str]:
    """Start ``khepera-lab serve`` as given, fetch its page, stop it with Ctrl-C; (page, output)."""
    process = subprocess.Popen(
        command, cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(process.stdout), daemon=True)  # type: ignore[arg-type]
    reader.start()
    try:
        line = wait_for(
            lambda: next((line for line in list(lines) if "running at" in line), None)
            or (process.poll() is not None and "exited"),
            timeout=SERVE_TIMEOUT,
            what="serve to print its URL",
        )
        assert "running at" in line, "".join(lines)
        with urllib.request.urlopen(line.split("running at", 1)[1].strip(), timeout=10) as response:
            page = response.read().decode()
        process.send_signal(signal.SIGINT)
        process.wait(timeout=30)
        reader.join(timeout=10)
    finally:
        if process.poll() is None:
            process.kill()
    return page, "".join(lines)


def test_serve_runs_from_the_unpacked_wheel_alone(wheel: Path, tmp_path: Path) -> None:
    unpacked = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(unpacked)
    code = WITHOUT_CHECKOUT + (
        "from khepera_lab.cli import main; import khepera_lab_app;"
        "assert khepera_lab_app.__file__.startswith(site), khepera_lab_app.__file__;"
        "code = main(['serve', 'single', '--port', sys.argv[3]]);"
        "assert 'app' not in sys.modules; sys.exit(code)"
    )
    page, out = serve_and_fetch(
        [sys.executable, "-c", code, str(unpacked), str(ROOT), str(free_port())], tmp_path
    )
    assert "<html" in page.lower()
    assert "stopped" in out, out


@pytest.mark.slow
def test_pip_install_into_a_fresh_venv_gives_a_working_serve_and_no_app_package(tmp_path: Path) -> None:
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    env = {**os.environ, "PIP_DISABLE_PIP_VERSION_CHECK": "1"}
    subprocess.run(
        [str(venv / "bin" / "pip"), "install", "--quiet", str(ROOT)],
        check=True,
        timeout=900,
        capture_output=True,
        env=env,
    )
    site = next((venv / "lib").glob("python3*/site-packages"))
    installed = {p.name for p in site.iterdir()}
    assert "app" not in installed and {"khepera_lab", "khepera_lab_app"} <= installed
    page, out = serve_and_fetch(
        [str(venv / "bin" / "khepera-lab"), "serve", "single", "--port", str(free_port())], tmp_path, env
    )
    assert "<html" in page.lower()
    assert "stopped" in out, out
