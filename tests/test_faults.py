"""Faults: sensor noise and dropout, a lossy radio, robot failures, and what the formation does about them."""

from __future__ import annotations

import hashlib
import math
from pathlib import Path

import numpy as np
import pytest

from khepera_lab.cli import main
from khepera_lab.experiments.runs import with_overrides
from khepera_lab.model.scenario import (
    ConstantControllerConfig,
    FaultsConfig,
    RobotFault,
    ScenarioError,
    StuckSensor,
    load_scenario,
    scenario_from_dict,
)
from khepera_lab.model.validation import InputError
from khepera_lab.sim.commands import InjectFault, SetFaults
from khepera_lab.sim.faults import fault_options
from khepera_lab.sim.sensors import ir_noise_table
from khepera_lab.sim.simulation import Simulation


def fingerprint(frames) -> str:
    digest = hashlib.sha256()
    for frame in frames:
        for array in (frame.poses, frame.wheel_speeds, frame.ir_raw, frame.distance_error):
            digest.update(np.ascontiguousarray(array).tobytes())
        digest.update(repr((frame.d_s, frame.d_s_seen)).encode())
    return digest.hexdigest()


def cooperative(name: str = "formation", **faults: object):
    return with_overrides(load_scenario(name), cooperative=True, faults=FaultsConfig(**faults))


@pytest.mark.parametrize("name", ["formation", "obstacles"])
def test_every_fault_at_zero_leaves_the_run_bit_identical(name: str) -> None:
    plain = load_scenario(name)
    zero = plain.model_copy(
        update={"faults": FaultsConfig(packet_loss=0.0, latency_steps=0, ir_dropout=0.0, ir_table_noise=False)}
    )
    assert fingerprint(Simulation(plain).run(500)) == fingerprint(Simulation(zero).run(500))


def test_a_faulty_run_repeats_exactly_with_its_seed_and_differs_with_another() -> None:
    scenario = cooperative(packet_loss=0.4, latency_steps=3, ir_table_noise=True, ir_dropout=0.1)
    a, b = Simulation(scenario).run(400), Simulation(scenario).run(400)
    assert fingerprint(a) == fingerprint(b)
    other = scenario.model_copy(update={"seed": scenario.seed + 1})
    assert fingerprint(Simulation(other).run(400)) != fingerprint(a)
    assert all(np.isfinite(f.poses).all() for f in a)


def test_a_total_blackout_freezes_the_leaders_d_s_until_the_timeout_drops_the_followers() -> None:
    simulation = Simulation(cooperative(blackout=(1.0, 1000.0), drop_timeout=2.0))
    frames = simulation.run(200)  # 10 s
    during = [f for f in frames if 1.05 <= f.time <= 2.95]
    assert len({round(f.d_s_seen, 12) for f in during}) == 1  # the last reports before the blackout
    assert len({round(f.d_s, 6) for f in during}) > 5  # while the true d_s moves on
    dropped_at = [e for f in frames for e in f.events if e.kind == "follower_dropped"]
    assert sorted(e.robot for e in dropped_at) == ["follower_1", "follower_2"]
    after = [f for f in frames if f.time > 3.1]
    assert all(f.dropped == (False, True, True) and f.d_s_seen == 0.0 for f in after)
    assert after[-1].link_age[1] == pytest.approx(after[-1].time - 0.95, abs=0.06)


def test_a_follower_whose_motors_stop_does_not_hold_the_leader_beyond_the_timeout() -> None:
    stopped = cooperative(robot_faults=(RobotFault(robot="follower_1", kind="stop", at=1.0),))
    frames = Simulation(stopped).run(1400)
    assert frames[-1].robot_faults[1] == "motors stopped"
    assert any(e.kind == "fault" and e.robot == "follower_1" for f in frames for e in f.events)
    moved = np.linalg.norm(frames[-1].poses[1, :2] - frames[25].poses[1, :2])
    assert moved < 0.02  # it really stopped
    arrival = next((f.time for f in frames if f.arrived), None)
    healthy = next(f.time for f in Simulation(cooperative()).run(1400) if f.arrived)
    assert arrival is not None and arrival <= healthy + 1.0  # the wait guard stops waiting for it


def test_wheel_wear_kidnap_and_repair() -> None:
    simulation = Simulation(cooperative())
    simulation.step()
    simulation.submit(InjectFault(RobotFault(robot="leader", kind="wheel", wheel="right", factor=0.25)))
    frame = simulation.step()
    assert frame.robot_faults[0] == "right wheel at 25%"
    simulation.submit(InjectFault(RobotFault(robot="follower_2", kind="kidnap", x=1.0, y=-1.0, theta=1.0)))
    frame = simulation.step()
    frame = simulation.step()
    assert frame.poses[2, :2] == pytest.approx((1.0, -1.0), abs=0.02)
    simulation.submit(InjectFault(RobotFault(robot="leader", kind="repair")))
    assert simulation.step().robot_faults == (None, None, None)
    simulation.submit(InjectFault(RobotFault(robot="nobody", kind="stop")))
    assert any(e.kind == "rejected" and "nobody" in e.message for e in simulation.step().events)


def test_the_worn_wheel_delivers_its_share_of_the_command() -> None:
    single = load_scenario("single")
    constant = single.controllers.model_copy(update={"leader": ConstantControllerConfig(v_left=0.08, v_right=0.08)})
    wheel = RobotFault(robot=single.robots[0].name, kind="wheel", factor=0.5)
    worn = single.model_copy(update={"controllers": constant, "faults": FaultsConfig(robot_faults=(wheel,))})
    frame = Simulation(worn).run(3)[-1]
    assert frame.wheel_speeds[0].tolist() == pytest.approx([0.04, 0.08])


def test_ir_faults_use_the_webots_noise_column_dropout_and_stuck_sensors() -> None:
    distance, fraction = ir_noise_table()
    assert fraction[0] == 0.0 and fraction[-1] == pytest.approx(0.1) and distance[-1] == pytest.approx(0.2)
    clean = Simulation(load_scenario("obstacles")).run(60)
    stuck = load_scenario("obstacles").model_copy(
        update={"faults": FaultsConfig(stuck_sensors=(StuckSensor(robot="leader", sensor=3, distance=0.05),))}
    )
    frames = Simulation(stuck).run(60)
    assert all(abs(float(f.ir_distance[0, 3]) - 0.05) < 1e-3 for f in frames)
    assert not np.array_equal(frames[-1].poses, clean[-1].poses)  # the leader avoids a phantom ahead
    dropout = load_scenario("obstacles").model_copy(update={"faults": FaultsConfig(ir_dropout=1.0)})
    blind = Simulation(dropout).run(5)
    assert all((f.ir_distance >= 0.199).all() for f in blind)  # every sensor reads nothing
    noisy = load_scenario("obstacles").model_copy(update={"faults": FaultsConfig(ir_table_noise=True)})
    assert not np.array_equal(Simulation(noisy).run(5)[-1].ir_raw, clean[4].ir_raw)


def test_live_fault_commands_change_the_radio_between_steps() -> None:
    simulation = Simulation(cooperative())
    simulation.run(10)
    simulation.submit(SetFaults(FaultsConfig(blackout=(0.0, 1e4), drop_timeout=0.5)))
    frames = simulation.run(30)
    assert frames[-1].dropped == (False, True, True) and frames[-1].link_age[1] > 1.0
    simulation.submit(SetFaults(FaultsConfig()))
    assert simulation.run(3)[-1].link_age == (0.0, 0.0, 0.0)


def test_fault_files_and_options_are_checked_in_one_line(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    base = load_scenario("formation").model_dump(mode="json")
    base["faults"] = {"packet_loss": 1.5}
    with pytest.raises(ScenarioError, match="packet_loss"):
        scenario_from_dict(base, "bad")
    base["faults"] = {"robot_faults": [{"robot": "ghost", "kind": "stop"}]}
    with pytest.raises(ScenarioError, match="ghost"):
        scenario_from_dict(base, "bad")
    with pytest.raises(InputError, match="packet_loss"):
        fault_options(FaultsConfig(), ["packet_loss=nan"])
    with pytest.raises(InputError, match="FIELD=VALUE"):
        fault_options(FaultsConfig(), ["radio=broken"])
    assert fault_options(FaultsConfig(), ["blackout=5,20", "ir_table_noise=on"], ["follower_1:stop@3"]).blackout == (
        5.0,
        20.0,
    )
    out = tmp_path / "run"
    code = main(
        [
            "run",
            "formation",
            "--duration",
            "4",
            "--cooperative",
            "--fault",
            "packet_loss=0.5",
            "--robot-fault",
            "follower_2:wheel@1",
            "--out",
            str(out),
        ]
    )
    assert code == 0
    import json

    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["max_link_age"] > 0 and metrics["faults"][0].startswith("robot 'follower_2'")
    header = (out / "trajectory.csv").read_text().splitlines()[0].split(",")
    assert header[-3:] == ["link_age", "dropped", "fault"]
    capsys.readouterr()
    assert main(["run", "formation", "--fault", "latency_steps=-1", "--out", str(out)]) == 2
    error = capsys.readouterr().err.strip()
    assert "latency_steps" in error and "\n" not in error
    assert math.isfinite(metrics["iae_total"])
