"""Villela (paper eq. 4-6) against hand-computed cases, the Braitenberg layer, formation shapes."""

from __future__ import annotations

import math

import pytest

from khepera_lab.controllers import BraitenbergLayer, Observation, controller_names, make_controller
from khepera_lab.model.robot import KheperaIV, saturate_wheels, unicycle_to_wheels, wheels_to_unicycle, wrap_angle
from khepera_lab.model.scenario import BraitenbergConfig, ConstantControllerConfig, VillelaControllerConfig
from khepera_lab.sim.formation import position_errors, shape_slots, slot_position

L = KheperaIV().axle_length
VILLELA = make_controller(VillelaControllerConfig(), KheperaIV())


def _villela(d: float, e: float, d_s: float = 0.0) -> tuple[float, float]:
    return VILLELA.wheel_speeds(Observation(d=d, e=e, d_s=d_s, cooperative=d_s > 0))


def test_villela_far_from_the_target_drives_at_v_max() -> None:
    # d = 0.5 > K_r = 0.05: V = V_max = 0.05; e = 0.3: omega = (pi/4)·sin(0.3) = 0.232101...
    v_left, v_right = _villela(0.5, 0.3)
    omega = math.pi / 4 * math.sin(0.3)
    assert v_left == pytest.approx(0.05 - omega * L / 2, abs=1e-12)
    assert v_right == pytest.approx(0.05 + omega * L / 2, abs=1e-12)
    assert (v_left + v_right) / 2 == pytest.approx(0.05)


def test_villela_inside_the_docking_radius_slows_in_proportion() -> None:
    # d = 0.03 < K_r: V = V_max·d/K_r = 0.05·0.03/0.05 = 0.03; e = 0: straight.
    assert _villela(0.03, 0.0) == pytest.approx((0.03, 0.03), abs=1e-12)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_villela_at_a_right_angle_turns_at_omega_max(sign: float) -> None:
    # e = ±pi/2: sin(e) = ±1, omega = ±pi/4; CCW positive: +pi/2 (target on the left) speeds the right wheel.
    v_left, v_right = _villela(1.0, sign * math.pi / 2)
    assert (v_right - v_left) / L == pytest.approx(sign * math.pi / 4, abs=1e-12)
    assert (v_right + v_left) / 2 == pytest.approx(0.05)


def test_villela_stops_inside_the_stop_radius() -> None:
    assert _villela(0.019, 1.0) == (0.0, 0.0)
    assert _villela(0.021, 0.0) == pytest.approx((0.021, 0.021))


def test_cooperative_villela_leader_applies_eq_6() -> None:
    # V = sat[0, V_max](K_p·d_l - K_f·d_s), K_p = V_max/K_r = 1, K_f = 2 (default)
    assert _villela(0.3, 0.0, d_s=0.1) == pytest.approx((0.05, 0.05))  # 0.3 - 0.2 = 0.1 -> saturated
    assert _villela(0.3, 0.0, d_s=0.13) == pytest.approx((0.04, 0.04))  # 0.3 - 0.26
    assert _villela(0.3, 0.0, d_s=0.2) == pytest.approx((0.0, 0.0))  # negative -> 0: the leader waits
    # The guard: a leader that waits does not turn in place either (it would swing every slot round)...
    assert _villela(0.3, math.pi / 2, d_s=0.2) == pytest.approx((0.0, 0.0))
    # ... and one slowed to 80 % of eq. 4's speed turns at 80 % of omega_max·sin(e).
    v_left, v_right = _villela(0.3, math.pi / 2, d_s=0.13)
    assert (v_left + v_right) / 2 == pytest.approx(0.04)
    assert v_right - v_left == pytest.approx(0.8 * math.pi / 4 * L)
    # Without cooperation (d_s = 0) it turns at omega_max·sin(e) whatever its speed.
    v_left, v_right = _villela(0.03, math.pi / 2)
    assert v_right - v_left == pytest.approx(math.pi / 4 * L)


def test_registry_knows_the_built_in_controllers() -> None:
    assert {"constant", "villela"} <= set(controller_names())
    constant = make_controller(ConstantControllerConfig(v_left=0.01, v_right=0.02), KheperaIV())
    assert constant.wheel_speeds(Observation(d=1.0, e=0.0)) == (0.01, 0.02)


def test_kinematic_conversions_are_inverse_and_ccw_positive() -> None:
    v, omega = wheels_to_unicycle(0.02, 0.06, L)
    assert v == pytest.approx(0.04) and omega == pytest.approx(0.04 / L) and omega > 0
    assert unicycle_to_wheels(v, omega, L) == pytest.approx((0.02, 0.06))
    assert saturate_wheels(0.5, -0.5, 0.1) == (0.1, -0.1)
    assert wrap_angle(math.pi) == math.pi and wrap_angle(-math.pi) == math.pi
    assert wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2)


NOTHING = [0.25] * 8
LAYER = BraitenbergLayer(BraitenbergConfig(), speed_scale=0.05)
SMOOTH = BraitenbergConfig(scale_with_speed=True, front_blend=0.25, front_release=0.5)
"""The layer's anti-chatter options (off by default: the shipped policies were trained on the authors' law)."""


def test_braitenberg_passes_commands_through_when_nothing_is_seen() -> None:
    assert LAYER.apply(0.031, -0.02, NOTHING) == (0.031, -0.02)
    behind = [0.05, 0.25, 0.25, 0.25, 0.25, 0.25, 0.05, 0.05]  # only the back sensors see something
    assert LAYER.apply(0.031, -0.02, behind) == (0.031, -0.02)


def test_braitenberg_turns_away_from_the_side_that_sees_something() -> None:
    left = list(NOTHING)
    left[1] = (
        0.1  # left sensor, closeness 0.5: add 6·0.05·0.5 = 0.15 to the left wheel, take it from the right
    )
    v_left, v_right = LAYER.apply(0.05, 0.05, left)
    assert (v_left, v_right) == pytest.approx((0.2, -0.1))
    right = list(NOTHING)
    right[5] = 0.1
    assert LAYER.apply(0.05, 0.05, right) == pytest.approx((-0.1, 0.2))


def test_braitenberg_front_weights_when_the_front_sensor_sees_something() -> None:
    seen = list(NOTHING)
    seen[3] = 0.1  # front, c = 0.5
    seen[2] = 0.15  # front-left, c = 0.25
    turn = 0.05 * (5 * 0.25 + 3 * 0.5)
    assert LAYER.apply(0.0, 0.0, seen) == pytest.approx((turn, -turn))
    smooth = BraitenbergLayer(SMOOTH, 0.05)
    assert smooth.apply(0.05, 0.05, seen) == pytest.approx((0.05 + turn, 0.05 - turn))


def test_braitenberg_turn_scales_with_the_forward_speed() -> None:
    right = list(NOTHING)
    right[5] = 0.1  # the obstacle on the right side: turn 0.15 to the left at full speed
    smooth = BraitenbergLayer(SMOOTH, 0.05)
    assert smooth.apply(0.025, 0.025, right) == pytest.approx((0.025 - 0.075, 0.025 + 0.075))
    # Turning on the spot (or backing off) gets no turn: a round robot cannot hit anything that way,
    # and the full turn there made a robot flip its wheels every step against its controller.
    assert smooth.apply(0.1, -0.1, right) == pytest.approx((0.1, -0.1))
    assert smooth.apply(-0.05, -0.05, right) == pytest.approx((-0.05, -0.05))
    assert LAYER.apply(0.1, -0.1, right) == pytest.approx((-0.05, 0.05))  # the authors' law


def test_braitenberg_front_law_fades_in_and_lets_go_slowly() -> None:
    layer = BraitenbergLayer(SMOOTH, 0.05)
    edge = list(NOTHING)
    edge[3] = 0.2 * (1 - 0.05)  # front closeness 0.05: a fifth of the front_blend (0.25)
    edge[4] = 0.1  # front-right closeness 0.5: the side law turns left, the front law right
    side = -0.05 * 4 * 0.5
    front = 0.05 * (3 * 0.05 + 2 * 0.5)
    v_left, _ = layer.apply(0.05, 0.05, edge, robot=0, time=0.0)
    assert v_left == pytest.approx(0.05 + 0.2 * front + 0.8 * side)
    # The front ray loses it: the front law's share falls by Ts / front_release (0.1) a step, not to 0.
    gone = list(edge)
    gone[3] = 0.25
    v_left, _ = layer.apply(0.05, 0.05, gone, robot=0, time=0.05)
    front_now = 0.05 * 2 * 0.5
    assert v_left == pytest.approx(0.05 + 0.1 * front_now + 0.9 * side)


def test_named_formation_shapes() -> None:
    wedge = shape_slots("wedge", 0.5, 2)
    assert [s.rho for s in wedge] == pytest.approx([0.5, 0.5])
    assert [s.phi for s in wedge] == pytest.approx([3 * math.pi / 4, -3 * math.pi / 4])
    assert [s.phi for s in shape_slots("line", 0.4, 2)] == pytest.approx([math.pi / 2, -math.pi / 2])
    assert [s.rho for s in shape_slots("column", 0.3, 3)] == pytest.approx([0.3, 0.6, 0.9])
    circle = shape_slots("circle", 0.6, 5)
    assert all(s.rho == 0.6 for s in circle) and len({round(s.phi, 6) for s in circle}) == 5
    diamond = shape_slots("diamond", 0.4, 3)
    positions = [slot_position(0.0, 0.0, 0.0, s) for s in diamond]
    assert positions[0][1] > 0 > positions[1][1] and positions[2][1] == pytest.approx(0.0)
    assert positions[2][0] < positions[0][0] < 0  # the tail is behind the two sides


def test_slot_and_errors_follow_the_leaders_frame() -> None:
    slot = shape_slots("wedge", 0.5, 1)[0]
    x, y = slot_position(1.0, 2.0, math.pi / 2, slot)  # leader heading +y: behind-left is (+x, -y)
    assert (x, y) == pytest.approx(
        (
            1.0 + 0.5 * math.cos(math.pi / 2 + 3 * math.pi / 4),
            2.0 + 0.5 * math.sin(math.pi / 2 + 3 * math.pi / 4),
        )
    )
    d, e = position_errors(0.0, 0.0, 0.0, -1.0, 0.0)
    assert d == 1.0 and e == pytest.approx(math.pi)
    d, e = position_errors(0.0, 0.0, math.pi / 2, 1.0, 0.0)
    assert e == pytest.approx(-math.pi / 2)


def test_override_mode_drives_alone_while_it_sees_ahead_and_holds_straight_after() -> None:
    layer = BraitenbergLayer(BraitenbergConfig(mode="override", hold_time=1.0), speed_scale=0.05)
    seen = list(NOTHING)
    seen[2] = 0.1  # front-left sensor, closeness 0.5: turn 4·0.05·0.5 = 0.1
    # the position controller's (-0.1, 0.1) is ignored: base speed 0.05 on both wheels plus the turn
    assert layer.apply(-0.1, 0.1, seen, robot=2, time=3.0) == pytest.approx((0.15, -0.05))
    assert layer.apply(-0.1, 0.1, NOTHING, robot=2, time=3.5) == (0.05, 0.05)  # holding straight
    assert layer.apply(-0.1, 0.1, NOTHING, robot=1, time=3.5) == (-0.1, 0.1)  # another robot: untouched
    assert layer.apply(-0.1, 0.1, NOTHING, robot=2, time=4.0) == (-0.1, 0.1)  # the hold is over


def test_override_mode_only_adds_a_turn_for_a_neighbour_alongside_and_starts_no_hold() -> None:
    """A robot driving beside another must not keep re-triggering its hold (issue 10)."""
    layer = BraitenbergLayer(BraitenbergConfig(mode="override", hold_time=1.0), speed_scale=0.05)
    beside = list(NOTHING)
    beside[1] = 0.1  # left sensor only, closeness 0.5: turn 6·0.05·0.5 = 0.15 added to the controller's
    for k in range(40):  # two seconds alongside
        assert layer.apply(0.02, 0.08, beside, robot=0, time=k * 0.05) == pytest.approx((0.17, -0.07))
    assert layer.apply(0.02, 0.08, NOTHING, robot=0, time=2.0) == (0.02, 0.08)  # no hold to sit out


def test_add_mode_without_hold_passes_through_as_soon_as_nothing_is_seen() -> None:
    seen = list(NOTHING)
    seen[5] = 0.1
    assert LAYER.apply(0.05, 0.05, seen, robot=0, time=1.0) == pytest.approx((-0.1, 0.2))
    assert LAYER.apply(0.031, 0.02, NOTHING, robot=0, time=1.05) == (0.031, 0.02)


def test_side_hold_lets_the_back_sensor_continue_a_turn_away_but_never_start_one() -> None:
    far = 0.25
    beside_left = [far, 0.08, far, far, far, far, far, far]  # the left sensor sees it
    behind_left = [0.06, far, far, far, far, far, far, far]  # it passed to the back-left sensor
    pivot_left = (-0.09, 0.1)
    plain = BraitenbergLayer(BraitenbergConfig(), 0.05)
    held = BraitenbergLayer(BraitenbergConfig(side_hold=True), 0.05)
    for layer in (plain, held):
        left, right = layer.apply(*pivot_left, beside_left, robot=0, time=0.0)
        assert left > right  # turned away from the left
    assert plain.apply(*pivot_left, behind_left, robot=0, time=0.05) == pivot_left  # the authors' law lets go
    left, right = held.apply(*pivot_left, behind_left, robot=0, time=0.05)
    assert left - right > pivot_left[0] - pivot_left[1]  # still turning away
    fresh = BraitenbergLayer(BraitenbergConfig(side_hold=True), 0.05)
    assert fresh.apply(*pivot_left, behind_left, robot=0, time=0.0) == pivot_left  # it cannot start a turn
    # Once nothing is seen at all, the hold ends.
    assert held.apply(*pivot_left, [far] * 8, robot=0, time=0.1) == pivot_left
    assert held.apply(*pivot_left, behind_left, robot=0, time=0.15) == pivot_left
