"""Runs of any length in flat memory: the frame-by-frame metrics against a direct computation from the
frames, and the streaming trajectory writer against the in-memory recorder."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from khepera_lab.experiments.metrics import MetricsAccumulator, compute_metrics
from khepera_lab.experiments.recorder import COLUMNS, Recorder, TrajectoryWriter
from khepera_lab.experiments.runs import stream_scenario
from khepera_lab.model.scenario import load_scenario
from khepera_lab.sim.simulation import Simulation


def test_accumulated_metrics_equal_sums_over_the_frames() -> None:
    frames = Simulation(load_scenario("formation")).run(300)
    accumulator = MetricsAccumulator()
    for frame in frames:
        accumulator.add(frame)
    d = np.array([f.distance_error for f in frames])
    period = frames[0].control_period
    assert accumulator.iae == pytest.approx(np.abs(d).sum(axis=0) * period, rel=1e-12)
    assert accumulator.ise == pytest.approx((d * d).sum(axis=0) * period, rel=1e-12)
    xy = np.array([f.poses[:, :2] for f in frames])
    path = np.linalg.norm(np.diff(xy, axis=0), axis=2).sum(axis=0)
    result = accumulator.result()
    assert [r.path_length for r in result.robots] == pytest.approx(path.tolist(), rel=1e-9)
    assert result.d_s_max == pytest.approx(max(f.d_s for f in frames))


def test_an_empty_accumulator_refuses_to_report() -> None:
    with pytest.raises(ValueError, match="no frames"):
        MetricsAccumulator().result()


def test_the_streamed_trajectory_is_the_recorded_one(tmp_path: Path) -> None:
    scenario = load_scenario("formation").model_copy(update={"duration": 6.0})
    recorder = Recorder(max_frames=10_000)
    csv_path, parquet_path = tmp_path / "run.csv", tmp_path / "run.parquet"
    with TrajectoryWriter(csv_path, parquet_path, chunk_frames=7) as writer:
        streamed = stream_scenario(scenario, lambda frame: (writer.write(frame), recorder.append(frame)))
    assert writer.frames == scenario.steps
    with csv_path.open() as handle:
        rows = list(csv.reader(handle))
    recorded = tmp_path / "recorded.csv"
    recorder.write_csv(recorded)
    with recorded.open() as handle:
        assert rows == list(csv.reader(handle))
    assert rows[0] == COLUMNS and len(rows) == 1 + scenario.steps * 3
    table = pq.read_table(parquet_path)
    assert table.num_rows == scenario.steps * 3 and table.column_names == COLUMNS
    assert streamed.to_dict() == compute_metrics(recorder.frames).to_dict()
    assert not list(tmp_path.glob("*.tmp"))


def test_a_failed_run_leaves_no_file_under_the_final_name(tmp_path: Path) -> None:
    frame = Simulation(load_scenario("single")).step()
    target = tmp_path / "run.csv"
    with pytest.raises(RuntimeError), TrajectoryWriter(target, None) as writer:
        writer.write(frame)
        raise RuntimeError("the run broke")
    assert not target.exists() and not list(tmp_path.iterdir())


def test_the_compact_recorder_gives_the_recorder_s_rows_and_keeps_the_last_frames() -> None:
    """The lab's recorder (numbers in blocks) gives exactly the rows of the frames it was given, across a
    reset into another scenario's robots, and only the last ``max_frames`` frames."""
    from khepera_lab.experiments.recorder import CompactRecorder
    from khepera_lab.model.scenario import DDPGControllerConfig, RobotFault
    from khepera_lab.sim.commands import InjectFault, Reset, SetController

    simulation = Simulation(load_scenario("formation"))
    full, compact = Recorder(max_frames=300), CompactRecorder(max_frames=300, block_rows=50)
    for step in range(700):
        if step == 100:
            simulation.submit(InjectFault(RobotFault(robot="follower_1", kind="stop", at=0.0)))
        if step == 200:
            simulation.submit(SetController("followers", DDPGControllerConfig()))
        if step == 450:
            simulation.submit(Reset(load_scenario("obstacles")))
        frame = simulation.step()
        full.append(frame)
        compact.append(frame)
    assert len(compact) == len(full) == 300
    assert list(compact.rows()) == list(full.rows())
    assert len(compact._numbers) <= 300 * 5 // 50 + 2  # old blocks are freed
    compact.clear()
    assert len(compact) == 0 and list(compact.rows()) == []
