"""`khepera-lab report`: every file it promises exists and is valid, and its numbers are compare's."""

from __future__ import annotations

import csv
import json
import xml.etree.ElementTree as ElementTree
from pathlib import Path

import matplotlib.image
import pytest

from khepera_lab.cli import main
from khepera_lab.experiments.report import run_report_experiments, write_report
from khepera_lab.experiments.runs import compare
from khepera_lab.model.scenario import load_scenario, save_scenario
from khepera_lab.model.validation import InputError

DURATION = 8.0
pytestmark = pytest.mark.slow  # the whole report, with figures: about 20 s


@pytest.fixture(scope="module")
def report(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("report")
    custom = load_scenario("single").model_copy(update={"name": "my_single"})
    save_scenario(custom, folder / "my_single.yaml")
    out = folder / "out"
    code = main(
        [
            "report",
            "--out",
            str(out),
            "--scenarios",
            f"formation,{folder / 'my_single.yaml'}",
            "--duration",
            str(DURATION),
            "--format",
            "png,svg",
        ]
    )
    assert code == 0
    return out


def test_every_linked_file_exists_and_is_a_valid_image_or_table(report: Path) -> None:
    index = (report / "index.md").read_text()
    linked = sorted({part.split(")")[0] for part in index.split("](")[1:]})
    assert len(linked) > 20
    for relative in linked:
        path = report / relative
        assert path.is_file(), relative
        if path.suffix == ".png":
            image = matplotlib.image.imread(path)
            assert image.shape[0] > 200 and image.shape[1] > 200 and image.std() > 0.01, relative
        elif path.suffix == ".svg":
            assert ElementTree.parse(path).getroot().tag.endswith("svg"), relative
        elif path.suffix == ".md":
            assert path.read_text().count("|") > 10, relative
    for scenario in ("formation", "my_single"):
        for kind in ("trajectory", "rewards", "wheels"):
            assert (report / scenario / f"ddpg_noncoop_{kind}.png").is_file()
            assert (report / scenario / f"villela_noncoop_{kind}.svg").is_file()
        assert (report / scenario / "surface_ddpg.png").is_file()
        assert (report / scenario / "surface_villela.png").is_file()
        assert (report / scenario / "overlay_noncoop.png").is_file()
    assert (report / "formation" / "ddpg_coop_trajectory.png").is_file()
    assert (report / "table1.md").read_text().count("0.43") >= 1  # the paper's ratio stands beside ours


def test_table_numbers_equal_what_compare_reports_for_the_same_runs(report: Path) -> None:
    with (report / "formation" / "table.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    assert {r["controllers"] for r in rows} == {"villela", "ddpg"}
    rows_compared = compare(load_scenario("formation"), ["villela", "ddpg"], [False, True], DURATION)
    for compared in rows_compared:
        ours = {
            (r["robot"]): r
            for r in rows
            if r["controllers"] == compared.controller_set and r["cooperative"] == str(compared.cooperative)
        }
        for robot in compared.metrics.robots:
            assert float(ours[robot.name]["iae"]) == robot.iae
            assert float(ours[robot.name]["ise"]) == robot.ise
        assert float(ours["total"]["iae"]) == compared.metrics.iae_total
    with (report / "table1.csv").open() as handle:
        table1 = {row["index"]: row for row in csv.DictReader(handle)}
    villela_coop = next(r for r in rows_compared if r.controller_set == "villela" and r.cooperative).metrics
    assert float(table1["IAE"]["our total Villela"]) == villela_coop.iae_total
    summary = json.loads((report / "metrics.json").read_text())["table1"]
    assert summary["scenario"] == "formation" and summary["cooperative"] is True


def test_the_report_runs_are_seeded_and_repeat_exactly() -> None:
    scenario = load_scenario("obstacles")
    first = run_report_experiments([scenario], duration=5.0)
    second = run_report_experiments([scenario], duration=5.0)
    assert [r.result.metrics for r in first] == [r.result.metrics for r in second]


def test_a_bad_format_or_scenario_is_a_clear_error(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert main(["report", "--out", str(tmp_path), "--format", "gif"]) == 2
    assert "unknown figure format" in capsys.readouterr().err
    assert main(["report", "--out", str(tmp_path), "--scenarios", "nowhere.yaml"]) == 2
    assert "no such scenario file" in capsys.readouterr().err


def test_a_scenario_name_cannot_lead_the_report_outside_its_folder(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    """A name is a folder of the report: '../x' or an absolute path must not write outside --out."""
    out = tmp_path / "report"
    for bad in ("../escaped", "/tmp/escaped", "a/../../escaped"):
        source = tmp_path / "bad.yaml"
        source.write_text(f"name: '{bad}'\nrobots: [{{name: r, role: leader, x: 0, y: 0}}]\n")
        assert main(["report", "--out", str(out), "--scenarios", str(source), "--duration", "1"]) == 2
        error = capsys.readouterr().err.strip()
        assert error.count("\n") == 0 and "name" in error, error
    # A Scenario object built in code skips the file's checks: the report refuses it before any run.
    forced = load_scenario("single").model_copy(update={"name": "../escaped"})
    with pytest.raises(InputError, match="would write outside"):
        write_report([forced], out, duration=1.0)
    assert not (tmp_path / "escaped").exists() and sorted(p.name for p in tmp_path.iterdir()) == ["bad.yaml", "report"]
