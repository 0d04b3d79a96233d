"""Software in the loop: the robot program of ``deploy/khepera4``, built with the simulator bridge, drives
the pymunk world (one process per robot, their radio over UDP on 127.0.0.1) and its closed loop matches
the Python controllers' run: every position within 5 mm over 30 s, the leader's arrival in the same
control period (the bar: within one). Also the bridge's refusals of a misbehaving program."""

from __future__ import annotations

import json
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from khepera_lab.controllers.sets import LEADER_SETTLE_RADIUS
from khepera_lab.deploy.bridge import SPEED_UNIT, BridgeError, SimulatorBridge, bridge_scenario
from khepera_lab.deploy.sil import build_program, ddpg_scenario, run_in_the_loop
from khepera_lab.experiments.runs import run_scenario, with_overrides
from khepera_lab.model.scenario import Scenario, load_scenario

from .helpers import parked_from

pytestmark = pytest.mark.skipif(shutil.which("cc") is None or shutil.which("make") is None, reason="needs cc and make")
TRAJECTORY_BAR = 0.005
DEADLINE = 60.0


def scenario(name: str, cooperative: bool, duration: float = 30.0, stop: str | None = None) -> Scenario:
    chosen = with_overrides(load_scenario(name), cooperative=cooperative, duration=duration)
    if stop is None:
        return chosen
    data = chosen.model_dump()
    data["faults"]["robot_faults"] = [{"robot": stop, "kind": "stop", "at": 5.0}]
    return Scenario.model_validate(data)


def check(comparison, bar: float = TRAJECTORY_BAR) -> None:
    error = comparison.position_error
    assert error.shape[0] == len(comparison.reference)
    assert error.max() <= bar, f"largest gap {error.max() * 1000:.3f} mm"
    arrival, programs = comparison.arrival(comparison.reference), comparison.arrival(comparison.programs)
    assert arrival is not None and programs is not None
    assert abs(arrival - programs) <= 1


def test_single_matches_the_python_controller(tmp_path: Path) -> None:
    comparison = run_in_the_loop(scenario("single", False), tmp_path, wait=DEADLINE)
    check(comparison)
    log = (tmp_path / "logs" / "robot.csv").read_text().splitlines()
    assert log[0].startswith("step,time,x,y") and len(log) == 1 + len(comparison.programs)


def test_three_programs_in_cooperative_formation_match_the_python_controllers(tmp_path: Path) -> None:
    comparison = run_in_the_loop(scenario("formation", True), tmp_path, wait=DEADLINE)
    check(comparison)
    assert len(comparison.programs[0].names) == 3
    waited = max(f.d_s_seen for f in comparison.programs)
    assert waited > 0.3  # the leader was told its followers' error: the radio and d_s ran


@pytest.mark.parametrize("hold", [0.25, 0.125])  # 5 periods; 2.5, which both round up to 3
def test_the_programs_hold_wheel_reversals_as_the_lab_does(tmp_path: Path, hold: float) -> None:
    """In `obstacles` the hold first acts at about 27 s. Until then the two runs are within 5 mm; the hold
    moves the lab's robots and the programs' robots 2 mm off the run without it within a period of each
    other, and it changes the run by more than 1 cm. After that, the two runs may part by a few
    centimetres: a reversal is a threshold, and odometry (the programs' pose, not the lab's) can put one
    run's command on the other side of it."""
    held = scenario("obstacles", True).model_dump()
    held["smoothing"]["reversal_hold"] = hold
    comparison = run_in_the_loop(Scenario.model_validate(held), tmp_path, wait=DEADLINE)
    unheld = run_scenario(ddpg_scenario(scenario("obstacles", True), "follower", "leader")).frames

    def off_unheld(frames) -> np.ndarray:
        return np.array([np.abs(a.poses[:, :2] - b.poses[:, :2]).max() for a, b in zip(unheld, frames, strict=True)])

    lab, robots = off_unheld(comparison.reference), off_unheld(comparison.programs)
    assert lab.max() > 0.01  # the hold changed this run
    acted, acted_on_robots = int(np.argmax(lab > 0.002)), int(np.argmax(robots > 0.002))
    assert robots.max() > 0.002 and abs(acted - acted_on_robots) <= 1, (acted, acted_on_robots)
    before = comparison.position_error[:acted]
    assert before.max() <= TRAJECTORY_BAR, f"{before.max() * 1000:.3f} mm"


def test_radio_messages_with_non_finite_or_garbled_values_are_ignored(tmp_path: Path) -> None:
    """Another machine on the network sends the robots nan poses (with a period number far ahead, which a
    follower would keep for the rest of the run), nan reports and garbage: the programs ignore them and the
    closed loop still matches the Python run. (A forged finite pose cannot be told from the leader's: the
    radio is unauthenticated, as the paper's is; the README says to keep the robots on their own network.)"""
    hostile = [
        b"P 999999999 nan nan nan", b"P 999999998 inf 0 0", b"R 0 0 nan 0 0 0 0 0", b"R 1 1 0.1 -inf 0 0 0 0",
        b"R 2 7 0.1 0 0 0 0 0", b"P", b"\xff" * 600, b"P 999999997 1e999 0 0",
    ]
    sent = {"count": 0}

    def intruder(ports, finished: threading.Event) -> None:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as radio:
            while not finished.wait(0.005):
                for port in ports:
                    radio.sendto(hostile[sent["count"] % len(hostile)], ("127.0.0.1", port))
                sent["count"] += 1

    comparison = run_in_the_loop(scenario("formation", True, 10.0), tmp_path, wait=DEADLINE, intruder=intruder)
    assert sent["count"] >= 5
    error = comparison.position_error
    assert error.max() <= TRAJECTORY_BAR, f"largest gap {error.max() * 1000:.3f} mm"


def test_the_programs_wait_guard_leaves_out_a_stopped_follower_as_the_lab_does(tmp_path: Path) -> None:
    comparison = run_in_the_loop(scenario("formation", True, 60.0, stop="follower_1"), tmp_path, wait=DEADLINE)
    check(comparison)
    left_out = [f.time for f in comparison.reference for e in f.events if e.kind == "follower_dropped"]
    assert left_out == [15.0]
    logged = (tmp_path / "logs" / "leader.csv").read_text().splitlines()
    d_s = {round(float(row.split(",")[1]), 2): float(row.split(",")[7]) for row in logged[1:]}
    # Before the drop the stopped follower's error counts; from 15 s on it does not.
    dropped = comparison.reference[300].distance_error[1]
    assert d_s[14.95] > dropped - 0.01 and d_s[15.0] < d_s[14.95] - dropped + 0.01


def talk(port: int, *lines: str, then: int = 0) -> tuple[socket.socket, list[str]]:
    """Send each line and read one answer to it, then read ``then`` more lines, all through one buffered
    reader (a second reader would miss what the first one had already buffered, e.g. a SENSE line that
    arrived with the WELCOME)."""
    connection = socket.create_connection(("127.0.0.1", port), timeout=DEADLINE)
    received: list[str] = []
    stream = connection.makefile("r")
    for line in lines:
        connection.sendall(line.encode() + b"\n")
        received.append(stream.readline().strip())
    received += [stream.readline().strip() for _ in range(then)]
    return connection, received


def misbehave(act: Callable[[SimulatorBridge], None]) -> str:
    """Run a 1 s `single` bridge, let ``act`` play its program, and return the error the run ended with."""
    bridge = SimulatorBridge(bridge_scenario(scenario("single", False, 1.0)), port=0, wait=5.0)
    outcome: dict[str, str] = {}

    def serve() -> None:
        try:
            bridge.run()
        except BridgeError as error:
            outcome["error"] = str(error)

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    try:
        act(bridge)
        thread.join(DEADLINE)
        assert not thread.is_alive()
    finally:
        bridge.close()
    return outcome["error"]


def test_the_bridge_refuses_a_program_that_misbehaves() -> None:
    def non_finite(bridge: SimulatorBridge) -> None:
        stranger, answers = talk(bridge.port, "HELLO nobody")
        assert answers[0].startswith("ERROR") and "robot" in answers[0]
        stranger.close()
        program, answers = talk(bridge.port, "HELLO robot", then=1)
        assert answers[0].startswith("WELCOME 0.05 ")
        first = answers[1].split()
        assert first[:4] == ["SENSE", "0", "0", "0"] and len(first) == 12
        program.sendall(b"WHEELS 0 nan 0.1\n")

    def endless_line(bridge: SimulatorBridge) -> None:
        program, _ = talk(bridge.port, "HELLO robot")
        program.sendall(b"W" * 2000)  # no line break, past the line limit

    def gone(bridge: SimulatorBridge) -> None:
        program, _ = talk(bridge.port, "HELLO robot")
        program.close()  # gone mid-run

    error = misbehave(non_finite)
    assert "robot" in error and "non-finite" in error
    assert "without a line break" in misbehave(endless_line)
    assert "disconnected" in misbehave(gone)
    with pytest.raises(BridgeError, match="loopback"):
        SimulatorBridge(bridge_scenario(scenario("single", False, 1.0)), host="0.0.0.0")


def test_the_leader_program_parks_at_its_goal_as_the_lab_does(tmp_path: Path) -> None:
    """The lab's DDPG leader parks inside 4 cm of its goal (``sets.LEADER_SETTLE_RADIUS``); the program,
    given ``--settle-radius``, parks in the same period: the wheels are 0 from then on in both runs."""
    comparison = run_in_the_loop(scenario("single", False), tmp_path, wait=DEADLINE)
    check(comparison)
    leader = comparison.reference[0].scenario.controllers.leader
    assert leader.settle_radius == LEADER_SETTLE_RADIUS

    parked, programs = parked_from(comparison.reference), parked_from(comparison.programs)
    assert parked is not None and programs is not None and abs(parked - programs) <= 1
    assert comparison.reference[parked].distance_error[0] < LEADER_SETTLE_RADIUS
    data = comparison.reference[0].scenario.model_dump()
    data["controllers"]["leader"]["settle_radius"] = 0.0
    unparked = run_scenario(Scenario.model_validate(data)).frames
    assert np.abs(unparked[-1].wheel_speeds[0]).max() > 0  # without the rule the actor keeps correcting


def test_the_robot_program_refuses_bad_options_in_one_line(tmp_path: Path) -> None:
    program = build_program("follower", tmp_path)
    for arguments, words in (
        (["--role", "leader", "--name", "r", "--period", "abc"], "--period must be a number"),
        (["--role", "wheel", "--name", "r"], "--role must be leader or follower"),
        (["--role", "follower", "--name", "f"], "needs --index"),
        (["--role", "leader", "--name", "r", "--pose", "1,2"], "--pose takes 3 numbers"),
        (["--role", "leader", "--name", "r", "--reversal-hold", "nan"], "--reversal-hold must be a number in [0, 5]"),
        (["--role", "leader", "--name", "r", "--settle-radius", "0.06"], "--settle-release (0.04) must be at least"),
        (["--role", "leader", "--name", "r", "--settle-radius", "-1"], "--settle-radius must be a number in [0, 1]"),
        (["--role", "leader", "--name", "r", "--bridge", "127.0.0.1:1"], "cannot connect"),
    ):
        done = subprocess.run([str(program), *arguments], capture_output=True, text=True, timeout=DEADLINE)
        assert done.returncode != 0 and words in done.stderr, (arguments, done.stderr)
        assert done.stderr.count("\n") == 1 or done.stderr.startswith(f"khepera4: {words}")


def test_with_firmware_speeds_the_world_drives_whole_speed_units(tmp_path: Path) -> None:
    comparison = run_in_the_loop(scenario("single", False, 5.0), tmp_path, wait=DEADLINE, firmware_speeds=True)
    units = np.array([f.wheel_speeds for f in comparison.programs]) / SPEED_UNIT
    assert np.abs(units).max() > 100  # it drove (0.1 m/s is 147 units)
    assert np.abs(units - np.rint(units)).max() < 1e-6
    assert 0 < comparison.position_error.max() < 0.02  # rounded, the loop drifts from Python's, but not far


def test_the_bridge_command_runs_a_program_and_writes_the_run(tmp_path: Path) -> None:
    program = build_program("follower", tmp_path / "build")
    out = tmp_path / "run"
    command = [sys.executable, "-m", "khepera_lab.cli", "bridge", "single", "--port", "0", "--duration", "2"]
    bridge = subprocess.Popen(
        [*command, "--wait", "30", "--out", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert bridge.stdout is not None
        first = bridge.stdout.readline()
        port = re.search(r"on 127\.0\.0\.1:(\d+), waiting for robot", first)
        assert port, first
        arguments = ["--role", "leader", "--name", "robot", "--bridge", f"127.0.0.1:{port.group(1)}"]
        done = subprocess.run(
            [str(program), *arguments, "--target", "-0.8,0.0"],
            capture_output=True,
            text=True,
            timeout=DEADLINE,
        )
        assert done.returncode == 0, done.stderr
        assert bridge.wait(timeout=DEADLINE) == 0, bridge.stderr.read() if bridge.stderr else ""
    finally:
        if bridge.poll() is None:
            bridge.kill()
            bridge.wait()
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["duration"] == pytest.approx(2.0, abs=0.06)
    rows = (out / "trajectory.csv").read_text().splitlines()
    assert len(rows) == 1 + 40 and ",bridge," in rows[1]


def test_sigterm_ends_the_program_cleanly_mid_run(tmp_path: Path) -> None:
    program = build_program("follower", tmp_path)
    bridge = SimulatorBridge(bridge_scenario(scenario("single", False, 600.0)), port=0, wait=5.0)
    outcome: dict[str, str] = {}
    driving = threading.Event()

    def serve() -> None:
        try:
            bridge.run(on_frame=lambda frame: driving.set() if frame.step >= 20 else None)
        except BridgeError as error:
            outcome["error"] = str(error)

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    arguments = ["--role", "leader", "--name", "robot", "--bridge", f"127.0.0.1:{bridge.port}", "--target", "-0.8,0"]
    process = subprocess.Popen([str(program), *arguments], stderr=subprocess.PIPE, text=True)
    try:
        assert driving.wait(DEADLINE) and process.poll() is None  # it is driving
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=DEADLINE) == 0  # through robot_io_close (on the robot: wheels stopped)
        thread.join(DEADLINE)
        assert not thread.is_alive() and "disconnected" in outcome["error"]
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
        bridge.close()
