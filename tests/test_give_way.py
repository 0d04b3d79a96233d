"""Giving way (``formation.pass_clearance``): a follower whose leader is in the way to its slot goes round
the leader's back instead of driving alongside it, and the liveness fallback's law keeps a waiting
leader creeping (``VillelaControllerConfig.floor``)."""

from __future__ import annotations

import math

import pytest

from khepera_lab.controllers.base import Observation
from khepera_lab.controllers.villela import VillelaController
from khepera_lab.deploy.policy import ExportError
from khepera_lab.deploy.sil import check_portable
from khepera_lab.experiments.layouts import PASS_CLEARANCE, SuiteConfig, generate_layout
from khepera_lab.model.robot import KheperaIV
from khepera_lab.model.scenario import DDPGControllerConfig, FallbackConfig, Slot, VillelaControllerConfig
from khepera_lab.rl.config import LEADER_WAIT_FLOOR
from khepera_lab.rl.train import validation_layout
from khepera_lab.sim.batch import batch_ready, unbatched_needs
from khepera_lab.sim.formation import GIVE_WAY_REACH, give_way_point, slot_position
from khepera_lab.sim.simulation import Simulation

from .helpers import refusal_of, scenario

LEADER_EAST = (0.0, 0.0, 0.0)
"""A leader at the origin facing +x."""


def test_a_follower_beside_its_leader_with_its_slot_across_aims_behind_the_leader() -> None:
    aim = give_way_point((0.0, 0.22), LEADER_EAST, (-0.35, -0.35), 0.25)
    assert aim is not None
    assert aim[0] < -0.2  # behind the leader (it faces +x), not in front of it
    assert math.hypot(*aim) == pytest.approx(0.25)  # the clearance from the leader's centre


def test_behind_is_behind_whichever_way_the_leader_faces() -> None:
    facing_west = give_way_point((0.0, 0.22), (0.0, 0.0, math.pi), (0.35, -0.35), 0.25)
    assert facing_west is not None and facing_west[0] > 0.2


@pytest.mark.parametrize(
    ("what", "follower", "slot", "clearance"),
    [
        ("slot on the follower's side", (0.0, 0.22), (-0.35, 0.35), 0.25),
        ("leader beyond the slot", (0.0, 0.3), (0.0, 0.15), 0.25),
        ("follower out of reach", (0.0, GIVE_WAY_REACH + 0.01), (0.0, -0.5), 0.25),
        ("path passes wide of the leader", (-0.3, 0.3), (-0.3, -0.3), 0.25),
        ("giving way off", (0.0, 0.22), (-0.35, -0.35), 0.0),
    ],
)
def test_a_follower_aims_at_its_slot_when(what: str, follower, slot, clearance: float) -> None:
    assert give_way_point(follower, LEADER_EAST, slot, clearance) is None, what


def _beside(pass_clearance: float) -> Simulation:
    """A follower on its leader's left whose slot is behind the leader on the right; the leader drives
    east to a goal 3 m away (the arena is 4 m wide) at Villela's speed and ignores the follower."""
    return Simulation(
        scenario(
            robots=[
                {"name": "leader", "role": "leader", "x": -1.5, "y": 0.0, "theta": 0.0},
                {"name": "f1", "role": "follower", "x": -1.5, "y": 0.22, "theta": 0.0},
            ],
            target={"x": 1.5, "y": 0.0},
            formation={"slots": [{"rho": 0.5, "phi": -3 * math.pi / 4}], "pass_clearance": pass_clearance},
            duration=30.0,
        )
    )


def _sideways(sim: Simulation, seconds: float) -> list[float]:
    """The follower's offset across the leader's track (m, + on the left) each control period, checking
    on the way that the Frames keep the slot and that nothing touches."""
    slot = Slot(rho=0.5, phi=-3 * math.pi / 4)
    offsets = []
    for _ in range(round(seconds / sim.scenario.control_period)):
        frame = sim.step()
        leader = frame.poses[0]
        at_slot = slot_position(leader[0], leader[1], leader[2], slot)
        assert frame.target_points[1] == pytest.approx(at_slot)
        assert frame.distance_error[1] == pytest.approx(math.dist(frame.poses[1, :2], at_slot))
        assert frame.d_s == pytest.approx(frame.distance_error[1])
        assert not frame.collisions.any()
        offsets.append(float(frame.poses[1, 1] - leader[1]))
    return offsets


def test_in_a_world_the_follower_goes_round_its_leader_and_without_it_runs_alongside() -> None:
    slot_side = -0.5 * math.sin(math.pi / 4)  # the slot's offset across the track
    sim = _beside(PASS_CLEARANCE)
    giving_way = _sideways(sim, 30.0)
    assert giving_way[-1] == pytest.approx(slot_side, abs=0.03)  # behind the leader, on its right
    crossed = next(k for k, offset in enumerate(giving_way) if offset < 0.0)
    assert crossed * sim.scenario.control_period < 16.0  # measured: 14 s
    straight = _sideways(_beside(0.0), 30.0)
    assert min(straight) > 0.15  # the whole 30 s on the leader's left, beside it


def test_beside_a_parked_leader_the_follower_drives_on_round_it_to_its_slot() -> None:
    """The point a follower steers by is not a place to stop: beside a leader parked at its goal, with
    no avoidance layer to push it on, it goes round the leader's back and docks at its slot."""
    sim = Simulation(
        scenario(
            robots=[
                {"name": "leader", "role": "leader", "x": 0.0, "y": 0.0, "theta": 0.0},
                {"name": "f1", "role": "follower", "x": -0.1, "y": 0.35, "theta": -math.pi / 2},
            ],
            target={"x": 0.0, "y": 0.0},
            formation={"slots": [{"rho": 0.495, "phi": -3 * math.pi / 4}], "pass_clearance": PASS_CLEARANCE},
            controllers={"leader": {"type": "villela"}, "follower": {"type": "villela", "stop_radius": 0.005}},
            avoidance={"enabled": False},
            duration=60.0,
        )
    )
    frames = sim.run()
    assert frames[-1].distance_error[1] < 0.01
    assert not frames[-1].collisions.any()


def test_a_ddpg_follower_giving_way_is_not_taken_for_drifting_by_the_fallback() -> None:
    """The liveness fallback judges a follower by its slot, not by the point it steers by (whose
    distance jumps back to the slot's when the path clears)."""
    base = _beside(PASS_CLEARANCE)
    config = base.scenario.model_copy(
        update={
            "controllers": base.scenario.controllers.model_copy(
                update={"follower": DDPGControllerConfig(cooperative_policy=None)}
            ),
            "fallback": FallbackConfig(enabled=True),
        }
    )
    frames = Simulation(config).run()
    assert not [e for f in frames for e in f.events if e.kind == "fallback_on"]
    assert frames[-1].distance_error[1] < 0.1


def test_the_suite_gives_way_and_training_validations_do_not() -> None:
    assert generate_layout(2025, 0, SuiteConfig()).formation.pass_clearance == PASS_CLEARANCE
    assert generate_layout(2025, 0, SuiteConfig(pass_clearance=0.0)).formation.pass_clearance == 0.0
    assert validation_layout(0).formation.pass_clearance == 0.0


def test_the_batch_refuses_giving_way_and_batch_ready_turns_it_off() -> None:
    layout = generate_layout(2025, 0, SuiteConfig())
    ready = batch_ready(layout)
    assert ready.formation.pass_clearance == 0.0
    assert unbatched_needs(ready) is None
    only_giving_way = ready.model_copy(
        update={"formation": ready.formation.model_copy(update={"pass_clearance": 0.2})}
    )
    assert unbatched_needs(only_giving_way) == "formation.pass_clearance"


@pytest.mark.parametrize("value", [-0.1, 0.5, "wide"])
def test_a_bad_pass_clearance_is_refused_naming_it(value: object) -> None:
    message = refusal_of(f"formation: {{shape: wedge, pass_clearance: {value}}}")
    assert "pass_clearance" in message and "\n" not in message.strip()


def test_villela_with_no_floor_is_eq_6_and_a_floor_keeps_a_waiting_leader_creeping() -> None:
    axle = KheperaIV().axle_length
    waiting = Observation(d=0.39, e=0.1, d_s=0.5, cooperative=True)
    paper = VillelaController(VillelaControllerConfig(), axle)
    assert paper.wheel_speeds(waiting) == (0.0, 0.0)  # K_p·d - K_f·d_s < 0: eq. 6 stands it still
    creeping = VillelaController(VillelaControllerConfig(floor=0.01), axle)
    assert creeping.linear_speed(0.39, 0.5) == pytest.approx(0.01)
    assert min(creeping.wheel_speeds(waiting)) > 0.0
    assert creeping.linear_speed(0.39) == paper.linear_speed(0.39)  # no d_s: the floor plays no part
    assert creeping.linear_speed(0.003, 0.5) == pytest.approx(paper.linear_speed(0.003))  # never above V_0


def test_the_fallback_law_creeps_at_the_ddpg_leader_priors_floor_unless_told_otherwise() -> None:
    assert FallbackConfig().controller.floor == LEADER_WAIT_FLOOR
    assert FallbackConfig.model_validate({"controller": {"k_f": 3.0}}).controller.floor == LEADER_WAIT_FLOOR
    assert FallbackConfig.model_validate({"controller": {"floor": 0.0}}).controller.floor == 0.0
    assert VillelaControllerConfig().floor == 0.0  # a robot's own Villela law is the paper's


@pytest.mark.parametrize("value", [-0.01, 2.0, "fast"])
def test_a_bad_floor_is_refused_naming_it(value: object) -> None:
    assert "floor" in refusal_of(f"controllers: {{leader: {{type: villela, floor: {value}}}}}")


def test_a_pass_clearance_a_follower_cannot_keep_is_refused() -> None:
    message = refusal_of("formation: {shape: wedge, pass_clearance: 0.1}")
    assert "pass_clearance 0.1" in message and "two body radii" in message


def test_software_in_the_loop_refuses_giving_way_and_the_fallback() -> None:
    layout = generate_layout(2025, 0, SuiteConfig(formation_frame="leader"))
    with pytest.raises(ExportError, match="pass_clearance") as refused:
        check_portable(layout)
    assert "fallback.enabled" in str(refused.value)
