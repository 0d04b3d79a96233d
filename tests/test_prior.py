"""The priors of the warm starts (khepera_lab.rl.prior): a cooperative leader's waiting, in both forms, and
a follower's law (Villela's at the wheel limit)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from khepera_lab.controllers.base import Observation
from khepera_lab.controllers.ddpg import load_policy
from khepera_lab.controllers.villela import VillelaController
from khepera_lab.model.robot import KheperaIV, saturate_wheels
from khepera_lab.model.scenario import VillelaControllerConfig
from khepera_lab.rl.config import LEADER_WAIT_FLOOR, LEADER_WAIT_GAIN, TaskConfig, default_task
from khepera_lab.rl.prior import (
    FOLLOWER_FIT,
    LAW_DOCKING_RADIUS,
    LAW_STOP_RADIUS,
    LAW_TURN_RATE,
    LEADER_FIT,
    fit_law_prior,
    fit_waiting_prior,
    keep_turn,
    villela_actions,
    waiting_actions,
)
from khepera_lab.rl.train import actor_spec, make_env

ROOT = Path(__file__).resolve().parents[1]


def test_the_prior_is_the_follower_at_zero_d_s_and_slows_along_its_path_as_d_s_grows() -> None:
    follower = load_policy("follower")
    task = default_task("leader")
    spec = actor_spec(task, (64, 64))
    names = tuple(spec.observation_names)
    rng = np.random.default_rng(0)
    states = rng.uniform(spec.observation_low, spec.observation_high, (200, len(names)))
    states[:, names.index("d_s")] = 0.0
    plain = follower(states[:, [names.index(n) for n in follower.observation_names]])
    assert np.allclose(waiting_actions(follower, names, states, 3.0), plain)
    states[:, names.index("d_s")] = 1.0
    slowed = waiting_actions(follower, names, states, 3.0)
    # Both wheels divided by 1 + 3·1 = 4: the same path (curvature), a quarter of the pace.
    assert np.allclose(slowed, plain / 4.0)


def test_the_fitted_prior_waits_in_the_network_and_reports_its_fit() -> None:
    follower = load_policy("follower")
    task = default_task("leader")
    spec = actor_spec(task, (64, 64))
    names = tuple(spec.observation_names)
    env = make_env(task)
    fitted, report = fit_waiting_prior(follower, spec, env, 3.0, seed=1, episodes=1, updates=2000)
    assert fitted.observation_names == spec.observation_names
    assert report["states"] == 3 * task.episode_steps and report["wait_gain"] == 3.0
    assert 0.0 < report["fit_rms_m_s"] < 0.02 and 0.0 < report["fit_rms_at_d_s_0_m_s"] < 0.02
    # Heading at its target 1 m ahead, nothing in sight: it drives on at d_s = 0 and nearly stops at 2 m.
    values = {"e": 0.0, "d": 1.0, "d_fine": 0.1, "d_s": 0.0}
    x = np.array([values.get(n, spec.observation_high[i]) for i, n in enumerate(names)])
    free = float(fitted(x).mean())
    x[names.index("d_s")] = 2.0
    waiting = float(fitted(x).mean())
    assert free > 0.06 and waiting < 0.5 * free
    # The same seed gives the same network.
    again, _ = fit_waiting_prior(follower, spec, make_env(task), 3.0, seed=1, episodes=1, updates=2000)
    assert all(np.array_equal(a[0], b[0]) for a, b in zip(fitted.layers, again.layers, strict=True))


def test_the_prior_is_refused_where_nothing_waits() -> None:
    follower = load_policy("follower")
    spec = actor_spec(default_task("follower"), (64, 64))
    with pytest.raises(ValueError, match=r"init_wait_gain.*d_s"):
        fit_waiting_prior(follower, spec, make_env(default_task("leader")), 3.0, seed=0)


def test_the_subtractive_form_is_eq_6_driving_on_far_from_the_goal_and_waiting_near_it() -> None:
    follower = load_policy("follower")
    spec = actor_spec(default_task("leader"), (64, 64))
    names = tuple(spec.observation_names)
    rng = np.random.default_rng(1)
    states = rng.uniform(spec.observation_low, spec.observation_high, (6, len(names)))
    # K_p = 0.1 / 0.05 = 2 per second; gain K_f = 3.2.
    states[:, names.index("d")] = [1.0, 1.0, 0.05, 0.05, 0.04, 0.5]
    states[:, names.index("d_s")] = [0.0, 0.5, 0.0, 0.5, 0.01, 0.3]
    plain = follower(states[:, [names.index(n) for n in follower.observation_names]])
    waited = waiting_actions(follower, names, states, 3.2, "subtract")
    factors = [1.0, 1.0, 1.0, 0.0, (0.08 - 0.032) / 0.08, (1.0 - 0.96) / 0.1]
    assert np.allclose(waited, plain * np.array(factors)[:, None])
    with pytest.raises(ValueError, match="init_wait_form"):
        waiting_actions(follower, names, states, 3.2, "sideways")


def test_villela_actions_are_the_lab_controller_at_the_wheel_limit() -> None:
    spec = actor_spec(default_task("follower"), (64, 64))
    names = tuple(spec.observation_names)
    robot = KheperaIV()
    config = VillelaControllerConfig(
        v_max=0.1, k_r=LAW_DOCKING_RADIUS, omega_max=LAW_TURN_RATE, stop_radius=LAW_STOP_RADIUS
    )
    law = VillelaController(config, robot.axle_length)
    rng = np.random.default_rng(2)
    states = rng.uniform(spec.observation_low, spec.observation_high, (300, len(names)))
    states[:10, names.index("d")] = 0.004  # inside the stop radius
    ours = villela_actions(names, states, 0.1, robot.axle_length)
    for row, wheels in zip(states, ours, strict=True):
        e, d = row[names.index("e")], row[names.index("d")]
        expected = saturate_wheels(*law.wheel_speeds(Observation(d=d, e=e)), 0.1)
        assert np.allclose(wheels, expected, atol=1e-12)
    assert (ours[:10] == 0.0).all() and np.abs(ours).max() <= 0.1


def test_the_law_prior_drives_a_follower_network_as_villela_at_the_wheel_limit() -> None:
    task = default_task("follower")
    spec = actor_spec(task, (64, 64))
    axle = KheperaIV().axle_length
    fitted, report = fit_law_prior(spec, make_env(task), seed=3, axle_length=axle, episodes=2, updates=1500)
    assert report["law"] == "villela" and report["v_max_m_s"] == 0.1
    assert report["states"] == 2 * task.episode_steps and 0.0 < report["fit_rms_m_s"] < 0.015
    assert (report["fit_learning_rate"], report["fit_schedule"]) == (FOLLOWER_FIT["learning_rate"], "constant")
    values = {"e": 0.0, "d": 0.5, "d_fine": 0.1}
    x = np.array([values.get(n, spec.observation_high[i]) for i, n in enumerate(spec.observation_names)])
    assert float(fitted(x).mean()) > 0.09  # it drives at (nearly) the wheel limit towards a far slot
    again, _ = fit_law_prior(spec, make_env(task), seed=3, axle_length=axle, episodes=2, updates=1500)
    assert all(np.array_equal(a[0], b[0]) for a, b in zip(fitted.layers, again.layers, strict=True))
    unicycle = TaskConfig(role="follower", action="unicycle")
    with pytest.raises(ValueError, match="init_law"):
        fit_law_prior(actor_spec(unicycle, (64, 64)), make_env(unicycle), seed=0, axle_length=axle)


def test_a_leaders_law_prior_is_eq_6_the_lab_controller_waiting_with_k_f() -> None:
    task = default_task("leader")
    spec = actor_spec(task, (64, 64))
    names = tuple(spec.observation_names)
    robot = KheperaIV()
    config = VillelaControllerConfig(
        v_max=0.1, k_r=LAW_DOCKING_RADIUS, omega_max=LAW_TURN_RATE, stop_radius=LAW_STOP_RADIUS, k_f=2.4
    )
    law = VillelaController(config, robot.axle_length)
    rng = np.random.default_rng(4)
    states = rng.uniform(spec.observation_low, spec.observation_high, (300, len(names)))
    ours = villela_actions(names, states, 0.1, robot.axle_length, k_f=2.4)
    for row, wheels in zip(states, ours, strict=True):
        seen = Observation(d=row[names.index("d")], e=row[names.index("e")], d_s=row[names.index("d_s")])
        assert np.allclose(wheels, saturate_wheels(*law.wheel_speeds(seen), 0.1), atol=1e-12)
    # The floor: where eq. 6 stands the leader still (2·0.3 − 2.4·0.5 < 0) it creeps at the floor, along
    # its free path; at its goal it still stops, and it never goes faster than free.
    probe = np.zeros((3, len(names)))
    probe[:, names.index("e")] = [0.0, 0.4, 0.0]
    probe[:, names.index("d")] = [0.3, 0.3, 0.004]
    probe[:, names.index("d_s")] = 0.5
    plain = villela_actions(names, probe, 0.1, robot.axle_length, k_f=2.4)
    creeping = villela_actions(names, probe, 0.1, robot.axle_length, k_f=2.4, floor=0.01)
    turn = law.omega_max * np.sin(0.4) * robot.axle_length / 2  # the free law's wheel difference / 2
    assert np.allclose(plain, 0.0) and np.allclose(creeping[0], [0.01, 0.01])
    assert np.allclose(creeping[1], [0.01 - 0.1 * turn, 0.01 + 0.1 * turn]) and np.allclose(creeping[2], 0.0)
    # Fitted on the leader task's states, each also with d_s redrawn and with d_s = 0.
    fitted, report = fit_law_prior(spec, make_env(task), seed=5, axle_length=robot.axle_length, k_f=2.4,
                                   episodes=2, updates=3000)  # fmt: skip
    # ... and each also with its heading and d_s redrawn (the goal behind it, every d_s).
    assert report["k_f"] == 2.4 and report["floor_m_s"] == 0.0 and report["states"] == 4 * 2 * task.episode_steps
    assert report["saturation"] == "turn first"
    assert 0.0 < report["fit_rms_m_s"] < 0.02
    # A leader's fit is the longer, annealed one unless told otherwise (here only its length is).
    assert (report["fit_updates"], report["fit_learning_rate"], report["fit_schedule"]) == (
        3000, LEADER_FIT["learning_rate"], "cosine"
    )
    with pytest.raises(ValueError, match="schedule 'linear'"):
        fit_law_prior(spec, make_env(task), seed=5, axle_length=robot.axle_length, schedule="linear")
    # 0.3 m from its goal, straight ahead: full speed with the formation in place; with d_s = 0.5 m eq. 6
    # leaves 2·0.3 − 2.4·0.5 < 0, so it waits.
    values = {"e": 0.0, "d": 0.3, "d_fine": 0.1, "d_s": 0.0}
    x = np.array([values.get(n, spec.observation_high[i]) for i, n in enumerate(names)])
    free = float(fitted(x).mean())
    x[names.index("d_s")] = 0.5
    assert free > 0.08 and float(fitted(x).mean()) < 0.2 * free


def test_a_leaders_law_keeps_its_turn_at_the_wheel_limit_and_gives_up_forward_speed() -> None:
    """Clipped wheel by wheel, Villela's law at the wheel limit turns at half its rate with its goal
    behind it; the leader's prior keeps the turn and slows instead."""
    assert keep_turn(0.135, 0.065, 0.1) == pytest.approx((0.1, 0.03))
    assert keep_turn(-0.135, -0.065, 0.1) == pytest.approx((-0.1, -0.03))
    assert keep_turn(-0.2, 0.25, 0.1) == pytest.approx((-0.1, 0.1))  # beyond the limit: on the spot
    assert keep_turn(0.05, 0.07, 0.1) == (0.05, 0.07)  # within it: unchanged
    task = default_task("leader")
    names = tuple(actor_spec(task, (64, 64)).observation_names)
    robot = KheperaIV()
    behind = np.zeros((1, len(names)))
    behind[0, names.index("e")], behind[0, names.index("d")] = -2.7, 1.5
    clipped = villela_actions(names, behind, 0.1, robot.axle_length, k_f=2.4)[0]
    first = villela_actions(names, behind, 0.1, robot.axle_length, k_f=2.4, turn_first=True)[0]
    turn = LAW_TURN_RATE * np.sin(-2.7) * robot.axle_length / 2  # the law's half wheel difference
    assert (clipped[1] - clipped[0]) / 2 == pytest.approx(turn / 2, rel=0.25)  # half the turn is lost
    assert (first[1] - first[0]) / 2 == pytest.approx(turn) and max(abs(first)) == pytest.approx(0.1)


def test_train_plans_the_recipes_starts() -> None:
    """The default leader starts from eq. 6 (no init_policy); ``--init`` or ``init_law=none`` start it from
    a policy instead, its follower when none is named."""
    from khepera_lab.cli.command import build_parser
    from khepera_lab.cli.train import training_plan

    def plan(*words: str) -> TaskConfig:
        return training_plan(build_parser().parse_args(["train", *words]))["task"]

    leader = plan("leader", "--follower", "runs/f/policy.safetensors")
    assert leader.init_law == "villela" and leader.init_policy is None and leader.init_wait_gain == LEADER_WAIT_GAIN
    assert leader.init_wait_floor == LEADER_WAIT_FLOOR
    assert leader.follower_policy == "runs/f/policy.safetensors"
    started = plan("leader", "--follower", "runs/f/policy.safetensors", "--task", "init_law=none")
    assert started.init_law == "none" and started.init_policy == "runs/f/policy.safetensors"
    assert started.init_wait_floor == 0.0  # the law prior's floor goes with it
    given = plan("leader", "--init", "follower")
    assert given.init_law == "none" and given.init_policy == "follower"
    assert plan("follower").init_law == "villela" and plan("follower", "--init", "none").init_law == "none"


@pytest.mark.parametrize(
    ("role", "extra"),
    [("leader", ["--task", "init_wait_form=subtract"]), ("leader", ["--task", "init_policy=follower"]),
     ("follower", ["--task", "init_law=villela", "--init", "follower"]), ("follower", ["--task", "init_wait_gain=2"]),
     ("follower", ["--task", "init_law=everything"]), ("leader", ["--task", "init_wait_form=sideways"]),
     ("leader", ["--task", "init_law=none", "--task", "init_wait_floor=0.02"])],
)  # fmt: skip
def test_train_refuses_a_law_prior_it_cannot_use_in_one_line(role: str, extra: list[str], tmp_path: Path) -> None:
    command = [sys.executable, "-m", "khepera_lab.cli", "train", role, "--steps", "10", "--out", str(tmp_path / "run")]
    done = subprocess.run(
        [*command, *extra],
        capture_output=True, text=True, timeout=120, cwd=ROOT,
    )  # fmt: skip
    assert done.returncode != 0 and "Traceback" not in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1, done.stderr
    assert re.search("init_law|init_wait_form|init_wait_gain|init_wait_floor", done.stderr), done.stderr
    assert not (tmp_path / "run" / "policy.safetensors").exists()
