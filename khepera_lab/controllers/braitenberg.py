"""Braitenberg obstacle avoidance: a layer after any position controller (paper §2.3, SPEC §3).

With closeness c_i = 1 - s_i/range (s_i the distance sensor i measures, ``range`` when it sees nothing):
when the front sensor sees something, the left wheel gets V·(5·c_FL + 3·c_F + 2·c_FR) added and the right
wheel the same subtracted; otherwise each side turns the robot away from what it sees, with weight 6 for
the side sensor and 4 for the diagonal one, each only where that sensor's distance exceeds
``min_side_distance`` (the authors' code, as data). With nothing in range the output equals the input.

Two modes (``BraitenbergConfig.mode``): ``add`` adds the turns to the position controller's speeds;
``override`` replaces them, while something is seen *ahead* (front-left, front or front-right sensor),
by ``speed_scale`` on both wheels plus the turns; with ``hold_time`` > 0 the robot keeps driving
straight at ``speed_scale`` that long after its last detection ahead. Something seen only beside the
robot (a neighbour driving alongside) gets the additive turn and starts no hold: it does not block the
way, and letting it re-trigger the hold kept a leader driving past its target for tens of seconds.

With ``side_hold`` the side law keeps turning a robot away while the obstacle it turned from has passed
to the back-diagonal sensor of that side (a hysteresis: that sensor cannot start a turn, only continue
one), so a robot pivoting towards its target does not flip between "the side sensor sees it" and
"nothing is seen" every step.
"""

from __future__ import annotations

import numpy as np

from khepera_lab.model.scenario import BraitenbergConfig

# Sensor order of the firmware (khepera_iv.toml): back-left, left, front-left, front, front-right,
# right, back-right, back.
BACK_LEFT, LEFT, FRONT_LEFT, FRONT, FRONT_RIGHT, RIGHT, BACK_RIGHT = 0, 1, 2, 3, 4, 5, 6


class BraitenbergLayer:
    """The avoidance layer of one simulation; remembers per robot when it last saw something."""

    def __init__(self, config: BraitenbergConfig, speed_scale: float) -> None:
        self.config = config
        self.speed_scale = speed_scale
        self.sensing_range = config.sensing_range
        self._last_seen: dict[int, float] = {}
        self._front_share: dict[int, tuple[float, float]] = {}
        """Per robot: (time, share of the front law) at its last call, for the release."""
        self._turning_from: dict[int, int] = {}
        """Per robot, with ``side_hold``: +1 while the side law turns it away from its left, -1 from its
        right, 0 otherwise (as of its last call)."""

    def closeness(self, distance: float) -> float:
        """0 at or beyond the sensing range, 1 at contact."""
        if distance >= self.sensing_range:
            return 0.0
        return 1.0 - max(distance, 0.0) / self.sensing_range

    def sees_anything(self, distances) -> bool:
        limit = self.sensing_range
        return any(distances[k] < limit for k in (LEFT, FRONT_LEFT, FRONT, FRONT_RIGHT, RIGHT))

    def sees_ahead(self, distances) -> bool:
        limit = self.sensing_range
        return any(distances[k] < limit for k in (FRONT_LEFT, FRONT, FRONT_RIGHT))

    def _held_back(self, distances, robot: int) -> tuple[float, float]:
        """With ``side_hold``: the closeness the back-diagonal sensors add to the side law (left, right),
        only on the side the robot was already turning away from."""
        if not self.config.side_hold:
            return 0.0, 0.0
        turning = self._turning_from.get(robot, 0)
        left = self.closeness(distances[BACK_LEFT]) if turning > 0 else 0.0
        right = self.closeness(distances[BACK_RIGHT]) if turning < 0 else 0.0
        return left, right

    def apply(
        self, v_left: float, v_right: float, distances, robot: int = 0, time: float = 0.0
    ) -> tuple[float, float]:
        """Wheel speeds after avoidance, from the 8 sensed distances of robot ``robot`` at ``time`` (s)."""
        cfg = self.config
        if not self.sees_anything(distances) and not any(self._held_back(distances, robot)):
            self._turning_from[robot] = 0
            last = self._last_seen.get(robot)
            if cfg.hold_time > 0 and last is not None and time - last < cfg.hold_time - 1e-9:
                return self.speed_scale, self.speed_scale
            return v_left, v_right
        if cfg.mode == "override" and self.sees_ahead(distances):
            self._last_seen[robot] = time
            v_left = v_right = self.speed_scale
        elif cfg.mode == "add":
            self._last_seen[robot] = time
        return self._turn_away(v_left, v_right, distances, robot, time)

    def _front_law_share(self, distances, robot: int, time: float) -> float:
        """How much of the front law applies: it fades in over ``front_blend`` of the front sensor's
        closeness, and lets go no faster than over ``front_release`` seconds, so an obstacle at the edge
        of the front ray (or passing from the front ray to a diagonal one) does not flip the turn."""
        cfg = self.config
        seen = self.closeness(distances[FRONT])
        share = (1.0 if seen > 0 else 0.0) if cfg.front_blend <= 0 else min(1.0, seen / cfg.front_blend)
        last = self._front_share.get(robot)
        if cfg.front_release > 0 and last is not None and 0 < time - last[0] < 1.0:
            share = max(share, last[1] - (time - last[0]) / cfg.front_release)
        self._front_share[robot] = (time, share)
        return share

    def _turn_away(
        self, v_left: float, v_right: float, distances, robot: int = 0, time: float = 0.0
    ) -> tuple[float, float]:
        c = self.closeness
        scale = self.speed_scale
        cfg = self.config
        floor = cfg.min_side_distance

        def term(index: int, weight: float) -> float:
            return weight * c(distances[index]) if distances[index] > floor else 0.0

        held_left, held_right = self._held_back(distances, robot)
        away_from_left = scale * (term(LEFT, cfg.side_weight) + term(FRONT_LEFT, cfg.diagonal_weight))
        away_from_right = scale * (term(RIGHT, cfg.side_weight) + term(FRONT_RIGHT, cfg.diagonal_weight))
        away_from_left += scale * cfg.diagonal_weight * held_left
        away_from_right += scale * cfg.diagonal_weight * held_right
        side_turn = away_from_left - away_from_right
        self._turning_from[robot] = (side_turn > 0) - (side_turn < 0)
        share = self._front_law_share(distances, robot, time)
        if share <= 0.0:
            drive = self._drive_share(v_left, v_right)
            return v_left + side_turn * drive, v_right - side_turn * drive
        w_fl, w_f, w_fr = cfg.front_weights
        front_turn = scale * (
            w_fl * c(distances[FRONT_LEFT]) + w_f * c(distances[FRONT]) + w_fr * c(distances[FRONT_RIGHT])
        )
        # The authors switch from the side law to the front law the moment the front sensor sees anything
        # (front_blend 0, front_release 0); an obstacle at the edge of the front ray then flips the turn
        # every step.
        turn = share * front_turn + (1.0 - share) * side_turn
        return v_left + turn * self._drive_share(v_left, v_right), v_right - turn * self._drive_share(v_left, v_right)

    def _drive_share(self, v_left: float, v_right: float) -> float:
        """How much of the turn applies: with ``scale_with_speed`` the forward speed's share of
        ``speed_scale`` (0 to 1). A round robot turning on the spot cannot hit anything, and the
        authors' full turn there fights the position controller: it turns away, the obstacle leaves the
        side sensor for the back one, the controller turns back, every step."""
        if not self.config.scale_with_speed:
            return 1.0
        return min(1.0, max(0.0, 0.5 * (v_left + v_right) / self.speed_scale))


def batch_layer_refusal(config: BraitenbergConfig) -> str | None:
    """Why :func:`apply_batch` cannot run ``config`` (the options that keep per-robot state over
    time), or None when it can."""
    if config.mode != "add":
        return f"avoidance.mode {config.mode!r} (the batched layer is the additive one)"
    for field in ("hold_time", "front_release"):
        if getattr(config, field) > 0:
            return f"avoidance.{field} {getattr(config, field)} (it keeps state per robot; the batched layer has none)"
    if config.side_hold:
        return "avoidance.side_hold (it keeps state per robot; the batched layer has none)"
    return None


def apply_batch(
    config: BraitenbergConfig, v_left: np.ndarray, v_right: np.ndarray, distances: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """:meth:`BraitenbergLayer.apply` on arrays: wheel speeds of any shape S and sensed distances of
    shape S + (8,), for the additive layer without per-robot state (see :func:`batch_layer_refusal`);
    a test holds it to the scalar layer's output."""
    refusal = batch_layer_refusal(config)
    if refusal is not None:
        raise ValueError(f"the batched avoidance layer cannot run {refusal}")
    limit, scale, floor = config.sensing_range, config.speed_scale, config.min_side_distance
    closeness = np.where(distances >= limit, 0.0, 1.0 - np.maximum(distances, 0.0) / limit)

    def term(index: int, weight: float) -> np.ndarray:
        return np.where(distances[..., index] > floor, weight * closeness[..., index], 0.0)

    away_from_left = scale * (term(LEFT, config.side_weight) + term(FRONT_LEFT, config.diagonal_weight))
    away_from_right = scale * (term(RIGHT, config.side_weight) + term(FRONT_RIGHT, config.diagonal_weight))
    side_turn = away_from_left - away_from_right
    front = closeness[..., FRONT]
    share = np.where(front > 0, 1.0, 0.0) if config.front_blend <= 0 else np.minimum(1.0, front / config.front_blend)
    w_fl, w_f, w_fr = config.front_weights
    front_turn = scale * (w_fl * closeness[..., FRONT_LEFT] + w_f * front + w_fr * closeness[..., FRONT_RIGHT])
    turn = np.where(share <= 0.0, side_turn, share * front_turn + (1.0 - share) * side_turn)
    if config.scale_with_speed:
        turn = turn * np.minimum(1.0, np.maximum(0.0, 0.5 * (v_left + v_right) / scale))
    seen = (distances[..., LEFT:RIGHT + 1] < limit).any(axis=-1)
    return np.where(seen, v_left + turn, v_left), np.where(seen, v_right - turn, v_right)
