"""DDPG: a real tiny training run, its checkpoint's round trip into the lab's numpy controller, and the
clear errors a bad checkpoint gets."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from khepera_lab.controllers import Observation, make_controller
from khepera_lab.controllers.ddpg import (
    ActorSpec,
    CheckpointError,
    input_values,
    load_actor_checkpoint,
    save_actor_checkpoint,
)
from khepera_lab.experiments.runs import run_scenario, with_overrides
from khepera_lab.model.robot import KheperaIV
from khepera_lab.model.scenario import DDPGControllerConfig, load_scenario
from khepera_lab.rl.ddpg import DDPGConfig
from khepera_lab.rl.train import default_task, run_training


def _tiny_config() -> DDPGConfig:
    return DDPGConfig(
        total_steps=400, learning_starts=100, batch_size=64, actor_hidden=(16, 16), critic_hidden=(32, 32)
    )


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("tiny") / "follower"
    task = default_task("follower")
    task.episode_steps, task.init_law = 100, "none"  # DDPG from scratch (the law prior: test_prior.py)
    summary = run_training(
        "follower", out, seed=5, task=task, ddpg=_tiny_config(), progress=False, eval_episodes=2
    )
    return out, summary


def test_training_writes_weights_config_and_learning_curve(tiny_run: tuple[Path, dict]) -> None:
    out, summary = tiny_run
    for name in ("policy.safetensors", "config.json", "learning_curve.csv", "learning_curve.png"):
        assert (out / name).stat().st_size > 0, name
    config = json.loads((out / "config.json").read_text())
    assert config["ddpg"]["seed"] == 5 and config["ddpg"]["total_steps"] == 400
    assert config["task"]["rewards"] == {
        "follower_e": 10.0,
        "follower_vd": 36.0,
        "leader_e": 10.0,
        "leader_vd": 12.0,
        "leader_ds": 10.0,
    }
    rows = (out / "learning_curve.csv").read_text().splitlines()
    assert rows[0].startswith("step,episode,return") and len(rows) == 1 + 4  # 400 steps of 100-step episodes
    assert summary["updates_per_s"] > 0


def test_training_is_deterministic_by_seed(tiny_run: tuple[Path, dict], tmp_path: Path) -> None:
    out, _ = tiny_run
    task = default_task("follower")
    task.episode_steps, task.init_law = 100, "none"  # DDPG from scratch (the law prior: test_prior.py)
    run_training(
        "follower", tmp_path, seed=5, task=task, ddpg=_tiny_config(), progress=False, eval_episodes=0
    )
    a, b = (
        load_actor_checkpoint(out / "policy.safetensors"),
        load_actor_checkpoint(tmp_path / "policy.safetensors"),
    )
    for (wa, ba), (wb, bb) in zip(a.layers, b.layers, strict=True):
        assert np.array_equal(wa, wb) and np.array_equal(ba, bb)


def test_checkpoint_loads_as_the_labs_ddpg_controller(tiny_run: tuple[Path, dict]) -> None:
    out, _ = tiny_run
    actor = load_actor_checkpoint(out / "policy.safetensors")
    assert actor.observation_names == default_task("follower").features
    assert actor.spec.hidden_sizes == (16, 16)
    controller = make_controller(
        DDPGControllerConfig(policy=str(out / "policy.safetensors"), cooperative_policy=None), KheperaIV()
    )
    ir = (0.02, 0.05, 0.1, 0.2, 0.2, 0.2, 0.15, 0.03)
    observation = Observation(d=0.5, e=0.3, ir_distance=ir)
    v_left, v_right = controller.wheel_speeds(observation)
    assert input_values(actor.observation_names, observation) == [0.3, 0.5, 0.5, *ir]
    expected = actor(np.array([0.3, 0.5, 0.5, *ir]))
    assert (v_left, v_right) == pytest.approx(tuple(expected))
    assert abs(v_left) <= 0.1 and abs(v_right) <= 0.1
    # ... and drives a real simulation.
    scenario = load_scenario("single").model_copy(
        update={
            "duration": 1.0,
            "controllers": load_scenario("single").controllers.model_copy(
                update={
                    "leader": DDPGControllerConfig(
                        policy=str(out / "policy.safetensors"), cooperative_policy=None
                    )
                }
            ),
        }
    )
    result = run_scenario(scenario)
    assert result.frames[-1].controllers == ("ddpg",) and result.frames[-1].controller_failures == (None,)


def _spec(inputs: int = 2) -> ActorSpec:
    names = ("e", "d", "d_s")[:inputs]
    return ActorSpec(
        names,
        (-3.0,) + (0.0,) * (inputs - 1),
        (3.0,) + (1.0,) * (inputs - 1),
        (3.0,) + (1.0,) * (inputs - 1),
        (4,),
        0.1,
    )


def _layers(inputs: int = 2) -> list[tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(0)
    return [(rng.normal(size=(4, inputs)), rng.normal(size=4)), (rng.normal(size=(2, 4)), rng.normal(size=2))]


def test_corrupt_checkpoint_is_rejected_clearly(tmp_path: Path) -> None:
    garbage = tmp_path / "garbage.safetensors"
    garbage.write_bytes(b"\x00\x01 this is not a checkpoint" * 10)
    with pytest.raises(CheckpointError, match="not a readable safetensors checkpoint"):
        load_actor_checkpoint(garbage)
    good = save_actor_checkpoint(tmp_path / "good.safetensors", _spec(), _layers())
    truncated = tmp_path / "truncated.safetensors"
    truncated.write_bytes(good.read_bytes()[:-20])
    with pytest.raises(CheckpointError, match="safetensors"):
        load_actor_checkpoint(truncated)
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_actor_checkpoint(tmp_path / "missing.safetensors")


def test_checkpoint_with_wrong_input_size_or_nan_is_rejected(tmp_path: Path) -> None:
    spec_two, layers_three = _spec(2), _layers(3)
    with pytest.raises(CheckpointError, match=r"layer 0 has weight \(4, 3\)"):
        load_actor_checkpoint(save_actor_checkpoint(tmp_path / "shape.safetensors", spec_two, layers_three))
    leader = save_actor_checkpoint(tmp_path / "leader.safetensors", _spec(3), _layers(3))
    with pytest.raises(CheckpointError, match=r"a position policy must not take d_s, got \['e', 'd', 'd_s'\]"):
        make_controller(DDPGControllerConfig(policy=str(leader), cooperative_policy=None), KheperaIV())
    layers = _layers()
    layers[1][0][0, 0] = np.nan
    with pytest.raises(CheckpointError, match="NaN"):
        load_actor_checkpoint(save_actor_checkpoint(tmp_path / "nan.safetensors", spec_two, layers))
    from safetensors.numpy import save_file

    save_file({"w": np.zeros(2, dtype=np.float32)}, str(tmp_path / "foreign.safetensors"))
    with pytest.raises(CheckpointError, match="not a khepera-lab DDPG actor"):
        load_actor_checkpoint(tmp_path / "foreign.safetensors")


def test_nan_or_misshapen_observation_is_a_clear_error(tmp_path: Path) -> None:
    actor = load_actor_checkpoint(save_actor_checkpoint(tmp_path / "a.safetensors", _spec(), _layers()))
    with pytest.raises(ValueError, match="not finite"):
        actor(np.array([np.nan, 0.5]))
    with pytest.raises(ValueError, match=r"expects 2 inputs \['e', 'd'\]"):
        actor(np.array([0.1, 0.5, 0.2]))


def test_shipped_policies_drive_the_lab_by_default() -> None:
    scenario = with_overrides(
        load_scenario("formation"), controller_set="ddpg", cooperative=True, duration=2.0
    )
    frames = run_scenario(scenario).frames
    assert frames[-1].controllers == ("ddpg", "ddpg", "ddpg")
    assert frames[-1].controller_failures == (None, None, None)
    assert np.abs(frames[-1].wheel_speeds).max() > 0.0


def test_lab_and_cli_help_work_without_torch() -> None:
    code = (
        "import sys; sys.modules['torch'] = None\n"
        "from khepera_lab.cli import build_parser\n"
        "from khepera_lab.experiments.runs import run_scenario, with_overrides\n"
        "from khepera_lab.model.scenario import load_scenario\n"
        "build_parser().format_help()\n"
        "r = run_scenario(with_overrides(load_scenario('single'), controller_set='ddpg', duration=1.0))\n"
        "assert r.frames[-1].controllers == ('ddpg',), r.frames[-1].controllers\n"
        "print('ok')\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip().endswith("ok")


def test_an_ir_aware_policy_samples_a_control_surface_as_in_free_space() -> None:
    """A surface over (e, d) has no IR readings: the policy sees nothing in range, and nothing fails."""
    from khepera_lab.controllers.surface import control_surface

    controller = make_controller(DDPGControllerConfig(), KheperaIV())
    surface = control_surface(controller, wheel_limit=0.1, d_range=(0.0, 1.0), resolution=(9, 5))
    assert np.isfinite(surface.v_left).all() and np.abs(surface.v_left).max() <= 0.1
    free = Observation(d=0.5, e=0.3, ir_distance=(0.2,) * 8)
    assert controller.wheel_speeds(Observation(d=0.5, e=0.3)) == pytest.approx(controller.wheel_speeds(free))


def test_a_ddpg_robot_stops_inside_its_stop_radius_and_the_actor_decides_outside() -> None:
    """Like Villela's: inside ``stop_radius`` both wheels are 0 whatever the actor says; outside it,
    and with a radius of 0, the command is the actor's own."""
    free = make_controller(DDPGControllerConfig(stop_radius=0.0), KheperaIV())
    stopping = make_controller(DDPGControllerConfig(stop_radius=0.03), KheperaIV())
    inside, outside = Observation(d=0.029, e=1.0), Observation(d=0.031, e=1.0)
    assert free.wheel_speeds(inside) != (0.0, 0.0)
    assert stopping.wheel_speeds(inside) == (0.0, 0.0)
    assert stopping.wheel_speeds(outside) == free.wheel_speeds(outside)
    with pytest.raises(ValueError, match="stop_radius"):
        DDPGControllerConfig(stop_radius=-0.01)


def test_a_settling_ddpg_robot_stops_at_a_parked_target_and_follows_a_moving_one() -> None:
    """``settle_radius``: inside it of a target that stood still since the last step the wheels are 0,
    and stay 0 until the target moves or the robot is beyond ``settle_release``; a moving target is
    followed by the actor however close it is."""
    free = make_controller(DDPGControllerConfig(), KheperaIV())
    settling = make_controller(DDPGControllerConfig(settle_radius=0.02, settle_release=0.04), KheperaIV())

    clock = iter(0.05 * k for k in range(100))

    def seen(d: float, target_x: float) -> Observation:
        return Observation(d=d, e=1.0, target_x=target_x, target_y=0.0, time=next(clock))

    assert settling.wheel_speeds(seen(0.01, 0.0)) != (0.0, 0.0)  # no motion of the target known yet
    assert settling.wheel_speeds(seen(0.01, 0.0)) == (0.0, 0.0)  # parked: settled
    assert settling.wheel_speeds(seen(0.035, 0.0)) == (0.0, 0.0)  # pushed a little: still settled
    assert settling.wheel_speeds(seen(0.045, 0.0)) == free.wheel_speeds(seen(0.045, 0.0))  # beyond the release
    assert settling.wheel_speeds(seen(0.01, 0.0)) == (0.0, 0.0)
    assert settling.wheel_speeds(seen(0.01, 0.005)) != (0.0, 0.0)  # the slot moves at 10 cm/s: followed
    settling.reset()
    assert not settling.settled
    with pytest.raises(ValueError, match="settle_radius"):
        DDPGControllerConfig(settle_radius=-0.01)
    with pytest.raises(ValueError, match="settle_release"):
        DDPGControllerConfig(settle_radius=0.03, settle_release=0.02)


@pytest.mark.parametrize(
    ("option", "words"),
    [
        (["--task", "distance_weight=many"], "--task distance_weight: 'many' is not a finite number"),
        (["--ddpg", "noise=pink"], "--ddpg noise: 'pink' is not one of 'gaussian', 'ou'"),
        (["--task", "speed=1"], "--task 'speed=1': expected FIELD=VALUE"),
    ],
)
def test_train_refuses_a_bad_setting_in_one_line_before_training(
    option: list[str], words: str, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    from khepera_lab.cli import main

    assert main(["train", "follower", *option, "--out", str(tmp_path / "run"), "--no-progress"]) == 2
    error = capsys.readouterr().err.strip()
    assert words in error and "\n" not in error
    assert not (tmp_path / "run").exists()


def test_caps_smoothness_penalises_an_actor_whose_actions_jump_and_is_off_by_default() -> None:
    import torch

    from khepera_lab.rl.config import DDPGConfig
    from khepera_lab.rl.ddpg import DDPG

    torch.manual_seed(0)
    obs = torch.tensor([[-2.5, 0.1], [2.5, 0.9]], dtype=torch.float32)
    next_obs = torch.flip(obs, dims=(0,))  # the next state of each is the other: a large jump in e
    plain = DDPG(_spec(), DDPGConfig())
    assert float(plain._smoothness(obs, next_obs, plain.actor(obs))) == 0.0
    smooth = DDPG(_spec(), DDPGConfig(smooth_temporal=1.0, smooth_spatial=1.0, smooth_sigma=0.1))
    with torch.no_grad():  # an actor whose action follows e steeply
        smooth.actor.net[0].weight.zero_()
        smooth.actor.net[0].weight[:, 0] = 5.0
        smooth.actor.net[0].bias.zero_()
    penalty = float(smooth._smoothness(obs, next_obs, smooth.actor(obs)))
    action, jumped = smooth.actor(obs), smooth.actor(next_obs)
    temporal = float(torch.linalg.vector_norm(action - jumped, dim=1).mean())
    assert temporal > 0.1 and penalty >= temporal  # the temporal term, plus a non-negative spatial one


def test_the_anchor_pulls_a_warm_started_actor_towards_its_start_and_is_off_by_default() -> None:
    """anchor_weight: 0 right after the warm start, growing as the actor moves away from it; no anchor
    without the weight (the default) or without a warm start."""
    import torch

    from khepera_lab.rl.config import DDPGConfig
    from khepera_lab.rl.ddpg import DDPG

    torch.manual_seed(0)
    start = DDPG(_spec(2), DDPGConfig()).numpy_actor()  # a position actor, as the follower
    obs = torch.tensor([[-1.0, 0.5, 0.2], [0.5, 0.9, 0.8]], dtype=torch.float32)
    plain = DDPG(_spec(3), DDPGConfig())
    plain.warm_start(start)
    assert plain.anchor is None and float(plain._anchoring(obs, plain.actor(obs))) == 0.0
    assert DDPG(_spec(3), DDPGConfig(anchor_weight=1.0)).anchor is None  # no warm start, nothing to hold to
    anchored = DDPG(_spec(3), DDPGConfig(anchor_weight=2.0))
    anchored.warm_start(start)
    assert float(anchored._anchoring(obs, anchored.actor(obs))) == pytest.approx(0.0, abs=1e-12)
    penalties = []
    for shift in (0.5, 1.0):
        with torch.no_grad():
            anchored.actor.net[0].bias.copy_(anchored.anchor.net[0].bias + shift)
        action = anchored.actor(obs)
        expected = 2.0 * float(((action - anchored.anchor(obs)) ** 2).sum(dim=1).mean())
        penalties.append(float(anchored._anchoring(obs, action)))
        assert penalties[-1] == pytest.approx(expected, rel=1e-6)
    assert 0 < penalties[0] < penalties[1]
    assert not any(p.requires_grad for p in anchored.anchor.parameters())  # the start itself stays put


def test_a_leader_validation_can_weigh_the_leaders_own_iae_less() -> None:
    """validation_leader_weight 1 scores the total IAE (the default, as before); 0 only the followers',
    so that a leader that waits for them is not ranked down for its own longer drive."""
    from khepera_lab.controllers.ddpg import load_policy
    from khepera_lab.rl.train import validate_in_formations

    leader, follower = load_policy("leader"), load_policy("follower")
    total = validate_in_formations(leader, default_task("leader"), 1, follower)
    followers_only = validate_in_formations(
        leader, dataclasses.replace(default_task("leader"), validation_leader_weight=0.0), 1, follower
    )
    assert 0 < followers_only["formation_total_iae"] < total["formation_total_iae"]
    assert followers_only["score"] > total["score"]
    assert followers_only["formation_arrivals"] == total["formation_arrivals"]


def test_a_unicycle_actor_reads_its_outputs_as_forward_and_turn_and_says_so_in_its_file(tmp_path: Path) -> None:
    from khepera_lab.controllers.ddpg import unicycle_wheels

    # Full speed ahead, a pivot, a curve scaled down together, clipping.
    np.testing.assert_allclose(unicycle_wheels(np.array([1.0, 0.0])), [1.0, 1.0])
    np.testing.assert_allclose(unicycle_wheels(np.array([0.0, 1.0])), [-1.0, 1.0])
    np.testing.assert_allclose(unicycle_wheels(np.array([1.0, 0.5])), [0.5 / 1.5, 1.0])
    np.testing.assert_allclose(unicycle_wheels(np.array([[5.0, -5.0]])), [[1.0, 0.0]])
    wheels = save_actor_checkpoint(tmp_path / "wheels.safetensors", _spec(), _layers())
    unicycle = save_actor_checkpoint(
        tmp_path / "unicycle.safetensors", dataclasses.replace(_spec(), output="unicycle"), _layers()
    )
    plain, turned = load_actor_checkpoint(wheels), load_actor_checkpoint(unicycle)
    assert plain.spec.output == "wheels" and turned.spec.output == "unicycle"
    # A wheels actor's file has no "output" entry (the shipped recipe's files are unchanged).
    assert '"output"' not in json.dumps(plain.spec.to_json()) and '"output"' in turned.spec.to_json()
    x = np.array([0.3, 0.7])
    raw = plain(x) / 0.1
    np.testing.assert_allclose(turned(x), 0.1 * unicycle_wheels(raw))
    assert np.all(np.abs(turned(x)) <= 0.1 + 1e-12)
    forged = tmp_path / "forged.safetensors"
    save_actor_checkpoint(forged, dataclasses.replace(_spec(), output="teleport"), _layers())
    with pytest.raises(CheckpointError, match="unknown output"):
        load_actor_checkpoint(forged)


def test_the_policy_cache_keeps_the_most_recently_used_few(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import shutil

    from khepera_lab.controllers import ddpg as module
    from khepera_lab.model.assets import resolve_policy

    monkeypatch.setattr(module, "CACHED_POLICIES", 2)
    monkeypatch.setattr(module, "_CACHE", module.OrderedDict())
    paths = [tmp_path / f"p{k}.safetensors" for k in range(3)]
    for path in paths:
        shutil.copy(resolve_policy("follower"), path)
    first = module.load_policy(paths[0])
    module.load_policy(paths[1])
    assert module.load_policy(paths[0]) is first  # used again: now the newest
    module.load_policy(paths[2])  # drops the least recently used, paths[1]
    assert [Path(key[0]).name for key in module._CACHE] == ["p0.safetensors", "p2.safetensors"]
